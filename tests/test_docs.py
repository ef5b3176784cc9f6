"""The documentation inside the repository matches the code and points only inside it.

- every dotted ``gem.…`` name in docs/*.md imports (a renamed function breaks this test,
  not a reader);
- every DEM adapter provides the names docs/engines.md lists;
- the scene-key block of docs/formats.md is what the schema generates, and its stages /
  contacts tables list exactly the columns the writer writes;
- every ``docs/model.md §N`` (and decisions/formats) cited in code exists as a heading;
- README links and paths resolve to files in the repository; nothing cites the
  specification outside the repository ("SPEC §").
"""

from __future__ import annotations

import importlib
import re

import pytest

from conftest import ROOT
from gem.core import records
from gem.core.constants import DEM_ENGINES
from gem.core.scenedoc import embedded, schema_markdown

DOCS = ROOT / "docs"
DOTTED = re.compile(r"`(gem(?:\.[A-Za-z_][A-Za-z0-9_]*)+)")


def resolve(dotted: str):
    """Import the longest module prefix of ``dotted`` and getattr the rest."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError:
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(dotted)


def doc_names(name: str) -> list[str]:
    """Dotted Python names in a doc; ``gem.<key>`` of the scene's [gem] table is a scene
    key, not a Python name."""
    from gem.core.scene import SCHEMA

    found = set(DOTTED.findall((DOCS / name).read_text(encoding="utf-8")))
    return sorted(n for n in found if not (n.count(".") == 1 and n[4:] in SCHEMA["gem"]))


@pytest.mark.parametrize("doc", ["engines.md", "model.md", "formats.md", "decisions.md"])
def test_every_name_the_docs_mention_exists(doc):
    names = doc_names(doc)
    if doc == "engines.md":
        assert len(names) >= 15, names
    missing = []
    for n in names:
        try:
            resolve(n)
        except (ImportError, AttributeError) as exc:
            missing.append(f"{n}: {exc}")
    assert not missing, missing


def test_adapters_provide_what_engines_md_lists():
    text = (DOCS / "engines.md").read_text(encoding="utf-8")
    table = text[text.index("## What a DEM adapter module provides") :]
    table = table[: table.index("\n\n", table.index("| name |"))]
    names = re.findall(r"^\| `([A-Za-z_]+)", table, flags=re.M)
    assert names == ["NAME", "available", "version", "export", "command", "parse"]
    for engine in DEM_ENGINES:
        mod = importlib.import_module(f"gem.engines.{engine}")
        for n in names:
            assert hasattr(mod, n), f"gem.engines.{engine} lacks {n}"
        assert mod.NAME == engine


def test_scene_keys_in_formats_md_are_generated_from_the_schema():
    """Regenerate with `python -m gem.core.scenedoc docs/formats.md` after a schema change."""
    assert embedded((DOCS / "formats.md").read_text(encoding="utf-8")) == schema_markdown()


def table_columns(text: str, heading: str) -> list[str]:
    part = text[text.index(heading) :]
    part = part[: part.index("\n\n", part.index("| column |"))]
    cols = []
    for line in part.splitlines()[3:]:
        cols += re.findall(r"`([a-z_0-9]+)`", line.split("|")[1])
    return cols


def test_formats_md_lists_the_run_directory_columns():
    text = (DOCS / "formats.md").read_text(encoding="utf-8")
    stages = table_columns(text, "### stages.csv")
    expected = [c for c in records.STAGE_COLUMNS if c != "effort"] + ["iterations", "steps"]
    assert sorted(stages) == sorted(expected)
    name = "contacts.parquet" if "### contacts.parquet" in text else "contacts.csv.gz"
    assert sorted(table_columns(text, f"### {name}")) == sorted(records.CONTACT_COLUMNS)


CITE = re.compile(r"docs/(model|decisions|formats)\.md (§\d+)")


def sections(doc: str) -> set[str]:
    text = (DOCS / f"{doc}.md").read_text(encoding="utf-8")
    return set(re.findall(r"^##+ (§\d+)", text, flags=re.M))


def tracked_files():
    import subprocess

    out = subprocess.run(
        ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    skip = ("reports/verify/", "reports/tradeoff/", "reports/bench/", "reports/paper/")
    skip += ("reference_runs/runs/",)
    return [ROOT / f for f in out if not f.startswith(skip) and (ROOT / f).is_file()]


def test_cited_sections_exist():
    have = {doc: sections(doc) for doc in ("model", "decisions", "formats")}
    bad = []
    for path in tracked_files():
        if path.suffix not in (".py", ".toml", ".md", ".ipynb", ".in"):
            continue
        for doc, sec in CITE.findall(path.read_text(encoding="utf-8", errors="replace")):
            if sec not in have[doc]:
                bad.append(f"{path.relative_to(ROOT)}: docs/{doc}.md {sec}")
    assert not bad, bad


def test_readme_points_only_inside_the_repository():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    targets = re.findall(r"\]\(([^)#]+)", text)
    targets += re.findall(r"`((?:docs|reports|reference_runs|gem)/[^`\s]*)`", text)
    assert targets
    for t in targets:
        assert not t.startswith(("..", "/")) and "://" not in t, t
        assert (ROOT / t).exists(), f"README points to {t}, which is not in the repository"
    assert "SPEC" not in text


# Files exempt from the check below while they are being rewritten (none now).
NOT_YET: set[str] = set()


def test_nothing_cites_the_outside_specification():
    bad = []
    for path in tracked_files():
        rel = str(path.relative_to(ROOT))
        if rel in NOT_YET or rel == "tests/test_docs.py":
            continue
        text = path.read_text(encoding="utf-8", errors="replace")
        if re.search(r"SPEC(\.md| ?§| section| \d)", text) or "shared/SPEC" in text:
            bad.append(rel)
        if "engine-contract.md" in text:  # replaced by docs/engines.md
            bad.append(f"{rel}: docs/engine-contract.md")
    assert not bad, bad
