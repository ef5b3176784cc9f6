"""The one run-directory writer and reader (docs/formats.md §3).

A run directory holds ``stages.csv``, ``contacts.parquet``, ``meta.json`` and, for DEM
engines, the engine's script and raw log. The contacts table is Parquet (zstd, float64 and
int64 columns: full precision at a fraction of the gzipped CSV's size and read time); run
directories written before it hold ``contacts.csv.gz`` (repr-exact CSV) and are read as
well. Which stages record their contacts is the scene's ``output.contacts`` rule
(:func:`gem.core.records.records_contacts`), applied here for every engine.

A run directory is written into a temporary sibling and renamed into place, so an
interrupted or failed run leaves nothing half-written, and the writer refuses to write a
NaN or infinity anywhere (loss of stability is recorded in ``meta.json``, never as
garbage numbers).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from gem.core.records import (
    CONTACT_COLUMNS,
    STAGE_COLUMNS,
    recorded_stage_mask,
    resolve_contact_rule,
)

if TYPE_CHECKING:
    import pandas as pd

FLOAT_FORMAT = "%.17g"  # repr-exact: slip tests and stress recomputation from files match memory
# Columns allowed to be empty (undefined, not NaN-as-number): see measures.mu_sigma.
MAY_BE_EMPTY = {"mu_sigma"}
CONTACTS_FILE = "contacts.parquet"
LEGACY_CONTACTS_FILE = "contacts.csv.gz"  # run directories written before Parquet
INT_CONTACT_COLUMNS = ("stage", "id1", "id2", "sliding")


@dataclass
class Run:
    path: Path | None  # the run directory; None for a run kept in memory (gem.run)
    stages: pd.DataFrame
    contacts_data: pd.DataFrame | None  # None: read from the directory on first use
    meta: dict
    packing_data: object = None  # the Packing, when the run was made from one in memory

    @property
    def contacts(self) -> pd.DataFrame:
        """The contacts table, read from the run directory when first asked for: most readers
        of a run (the CLI's summary, sweeps' stage metrics) need only its stages, and random141's
        contacts take longer to read than the rest of the run."""
        if self.contacts_data is None:
            self.contacts_data = read_contacts(self.path)
        return self.contacts_data

    @contacts.setter
    def contacts(self, table: pd.DataFrame) -> None:
        self.contacts_data = table

    @property
    def engine(self) -> str:
        return self.meta.get("engine", "?")

    def packing(self):
        """The packing the run started from (a :class:`gem.core.packing.Packing`)."""
        if self.packing_data is not None:
            return self.packing_data
        from gem.core.errors import BadInput
        from gem.core.packing import read_packing

        resolved = ((self.meta.get("scene") or {}).get("packing") or {}).get("resolved_path")
        if self.path is not None and (Path(self.path) / "packing.csv").is_file():
            resolved = str(Path(self.path) / "packing.csv")  # the copy the run carries
        if resolved and Path(resolved).is_file():
            self.packing_data = read_packing(resolved)
            return self.packing_data
        raise BadInput("the run's packing file is gone", file=resolved, key="meta.scene.packing")


def stage_columns(stages) -> list[str]:
    """The stages table's column order: STAGE_COLUMNS, then the engine's own columns (of a
    DataFrame or a mapping of column names to arrays)."""
    names = list(stages.columns if _is_frame(stages) else stages)
    cols = _effort_columns(names)
    return cols + [c for c in names if c not in cols]


def _is_frame(table) -> bool:
    """Whether ``table`` is a DataFrame, without importing pandas: pandas is imported where a
    table is read or built as a DataFrame, not at import (a GEM run writes its directory
    from arrays and needs none: decisions §20), and an object cannot be a DataFrame of a
    pandas that no module has imported."""
    pd = sys.modules.get("pandas")
    return pd is not None and isinstance(table, pd.DataFrame)


def table_columns(table) -> dict[str, np.ndarray]:
    """A table as {column: numpy array}, in column order: a DataFrame (numeric extension
    columns as float64 with NaN for a missing value) or a mapping of names to arrays. The
    writer works on these: pandas 3 takes ~20-40 µs per column access here, and a stages
    table of 38 columns was selected, checked and written column by column several times."""
    if not _is_frame(table):
        return {name: np.asarray(values) for name, values in table.items()}
    import pandas as pd

    out = {}
    for name, col in table.items():
        dtype = col.dtype
        if isinstance(dtype, np.dtype) or pd.api.types.is_bool_dtype(dtype):
            out[name] = col.to_numpy()
        elif pd.api.types.is_numeric_dtype(dtype):
            out[name] = col.to_numpy(dtype=float, na_value=np.nan)
        else:
            out[name] = col.to_numpy()
    return out


def _n_rows(columns: dict) -> int:
    return len(next(iter(columns.values()))) if columns else 0


def _first_non_finite(columns: dict) -> tuple[str, int] | None:
    """The first NaN or inf in a numeric column (but MAY_BE_EMPTY) of :func:`table_columns`
    as (column, row): the first such column in column order, its first bad row."""
    for name, values in columns.items():
        if values.dtype.kind not in "fc" or name in MAY_BE_EMPTY:
            continue
        bad = ~np.isfinite(values)
        if bad.any():
            return str(name), int(np.flatnonzero(bad)[0])
    return None


_CSV_SPECIAL = re.compile(r'[,"\r\n]')


def stages_csv_text(columns: dict) -> str:
    """``pd.DataFrame(columns).to_csv(index=False, float_format=FLOAT_FORMAT, na_rep="")``,
    byte for byte, written column by column (pandas' writer took 1.8 ms for random141's 20
    coarse stages, a thirtieth of the whole run). Floats as FLOAT_FORMAT, NaN empty;
    integers and booleans as ``str``; text as it is. A table pandas would quote (a text cell
    with a comma, quote or line break, an empty one) or of another dtype goes to pandas."""

    def by_pandas():
        import pandas as pd

        return pd.DataFrame(columns).to_csv(index=False, float_format=FLOAT_FORMAT, na_rep="")

    special = _CSV_SPECIAL.search
    if any(special(str(c)) for c in columns):
        return by_pandas()
    cells = []
    for values in columns.values():
        kind = values.dtype.kind
        if kind == "f":
            cells.append(["" if v != v else FLOAT_FORMAT % v for v in values.tolist()])
        elif kind in "iub":
            cells.append([str(v) for v in values.tolist()])
        elif kind == "O" and all(type(v) is str and v and not special(v) for v in values):
            cells.append(values.tolist())
        else:
            return by_pandas()
    lines = [",".join(map(str, columns))]
    lines += [",".join(row) for row in zip(*cells)]
    return "\n".join(lines) + "\n"


def _check_finite(columns: dict, what: str) -> None:
    """No NaN or inf in a numeric column (but MAY_BE_EMPTY) of a table to be written."""
    hit = _first_non_finite(columns)
    if hit is not None:
        raise ValueError(f"refusing to write non-finite {what}.{hit[0]} at row {hit[1]}")


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def meta_json_text(meta: dict) -> str:
    """meta.json's text: sorted keys, indent 2, numpy scalars and arrays as JSON numbers
    and lists; ValueError for a non-finite number (no NaN reaches an output file)."""
    try:
        text = json.dumps(meta, default=_json_default, allow_nan=False, indent=2, sort_keys=True)
    except ValueError as exc:
        if "Out of range float" not in str(exc):
            raise
        raise ValueError("refusing to write a non-finite number into meta.json") from None
    return text + "\n"


RUN_MARKERS = ("meta.json", "stages.csv")  # files every run directory has


def is_run_dir(path) -> bool:
    """True for a directory that a run wrote (the only kind ``write_run`` may replace)."""
    path = Path(path)
    return path.is_dir() and all((path / name).is_file() for name in RUN_MARKERS)


def select_contacts(stages, contacts, meta: dict):
    """Keep the contacts of the stages the scene's ``output.contacts`` rule records.

    ``stages`` and ``contacts``: :func:`table_columns` dicts. The rule and the sphere count
    come from ``meta`` (``scene.output.contacts``, ``n_spheres``, both written by every
    engine); without them everything is kept.
    Returns (contacts, the ``contacts_recorded`` entry for meta.json or None).
    """
    rule = (meta.get("scene") or {}).get("output", {}).get("contacts")
    n_spheres = meta.get("n_spheres")
    if rule is None or n_spheres is None:
        return contacts, None
    n = _n_rows(stages)
    mask = recorded_stage_mask(rule, stages, int(n_spheres)) if n else np.zeros(0, bool)
    kept = np.asarray(stages["stage"], dtype=int)[mask] if n else np.zeros(0, int)
    if _n_rows(contacts) and not mask.all():
        rows = np.isin(np.asarray(contacts["stage"], dtype=int), kept)
        contacts = {name: values[rows] for name, values in contacts.items()}
    info = {
        "rule": rule,
        "resolved": resolve_contact_rule(rule, int(n_spheres)),
        "n_stages": int(len(kept)),
        "all_stages": bool(mask.all()),
    }
    return contacts, info


def write_contacts(contacts, path) -> None:
    """The contacts table (a DataFrame or :func:`table_columns` dict) as Parquet: int64
    ids/flags, float64 values, zstd, no index.

    Same data, same bytes (no timestamps in Parquet metadata), so regression diffs of
    identical runs stay quiet.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    cols = {}
    for c in CONTACT_COLUMNS:
        int_column = c in INT_CONTACT_COLUMNS
        values = np.ascontiguousarray(contacts[c], dtype=np.int64 if int_column else np.float64)
        # the array over the numpy buffer, as pa.array makes it, but without pa.array's test
        # for pandas objects, which imports pandas (0.2 s of a GEM run's start-up: §20)
        kind = pa.int64() if int_column else pa.float64()
        cols[c] = pa.Array.from_buffers(kind, len(values), [None, pa.py_buffer(values)])
    floats = [c for c in CONTACT_COLUMNS if c not in INT_CONTACT_COLUMNS]
    # float64 mantissas barely compress as they are; split into byte streams (exponent
    # bytes together) they do: random141's GEM contacts 12.3 MB instead of 18.2 MB
    # (csv.gz: 19.0 MB). Dictionaries only for the repetitive integer columns.
    # into memory, then one write: the same bytes as pq.write_table(table, path), without
    # the per-file cost of arrow's own file stream (random141's 20 coarse stages: 1.3 ms
    # → 0.9 ms of a 55 ms run)
    sink = pa.BufferOutputStream()
    pq.write_table(
        pa.table(cols),
        sink,
        compression="zstd",
        use_dictionary=list(INT_CONTACT_COLUMNS),
        use_byte_stream_split=floats,
    )
    Path(path).write_bytes(memoryview(sink.getvalue()))


def read_contacts(path) -> pd.DataFrame:
    """The contacts table of a run directory: ``contacts.parquet``, else the older
    ``contacts.csv.gz``; the same columns and dtypes either way. A file that is not such a
    table is :class:`BadInput` naming it."""
    import pandas as pd

    from gem.core.errors import BadInput

    path = Path(path)
    file = path / CONTACTS_FILE
    try:
        if file.is_file():
            import pyarrow.parquet as pq

            table = pq.read_table(file).to_pandas()
        else:
            file = path / LEGACY_CONTACTS_FILE
            table = pd.read_csv(file)
    except (OSError, ValueError, pd.errors.ParserError) as exc:  # ArrowInvalid: a ValueError
        raise BadInput(f"not a contacts table ({_first_line(exc)})", file=file) from None
    missing = [c for c in CONTACT_COLUMNS if c not in table.columns]
    if missing:
        raise BadInput("missing column", file=file, key=missing[0])
    return table


def _first_line(exc: Exception) -> str:
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]


def _effort_columns(columns) -> list[str]:
    """STAGE_COLUMNS with the effort column as the table names it (GEM's iterations, the
    DEM engines' steps)."""
    effort = "iterations" if "iterations" in columns else "steps"
    return [effort if c == "effort" else c for c in STAGE_COLUMNS]


def read_stages(file) -> pd.DataFrame:
    """A run's stages.csv, checked as a run writes it: every STAGE_COLUMNS column present,
    numeric where it is a number, and finite (but MAY_BE_EMPTY). A file that is not such a
    table — hand-edited, truncated, NaN — is :class:`BadInput` naming file, column and row,
    never a comparison that silently skips the bad value."""
    import pandas as pd

    from gem.core.errors import BadInput

    file = Path(file)
    try:
        stages = pd.read_csv(file)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise BadInput(f"not a stages table ({_first_line(exc)})", file=file) from None
    columns = _effort_columns(stages.columns)
    for col in columns:
        if col not in stages.columns:
            raise BadInput("missing column", file=file, key=col)
    if not len(stages):
        return stages
    numbers = [c for c in columns if c != "phase"]
    for col in numbers:
        values = stages[col]
        if not pd.api.types.is_numeric_dtype(values):
            bad = pd.to_numeric(values, errors="coerce").isna() & values.notna()
            row = int(np.flatnonzero(bad.to_numpy())[0]) if bad.any() else 0
            raise BadInput(
                "not a number", file=file, key=f"{col} at row {row}", value=values.iloc[row]
            )
    hit = _first_non_finite(table_columns(stages[numbers]))  # write_run's _check_finite
    if hit is not None:
        col, row = hit
        raise BadInput(
            "not finite (a run never writes NaN or inf)",
            file=file,
            key=f"{col} at row {row}",
            value=float(stages[col].iloc[row]),
        )
    return stages


def contacts_file(path) -> Path | None:
    """The contacts file a run directory holds (Parquet or the older CSV), or None."""
    for name in (CONTACTS_FILE, LEGACY_CONTACTS_FILE):
        if (Path(path) / name).is_file():
            return Path(path) / name
    return None


def probe_writable(path, *, directory: bool = True) -> None:
    """Raise :class:`BadInput` unless a directory can be made (or replaced) at ``path`` and
    written into, before any work: its nearest existing ancestor, and ``path`` itself if it
    is a directory already, must take a new entry (tried with a temporary directory that
    is removed at once: permission bits say nothing to root). Nothing is left behind.
    ``directory=False``: ``path`` is a file to be written (an existing file is replaced, an
    existing directory is refused)."""
    from gem.core.errors import BadInput

    path = Path(path).absolute()
    if directory and path.exists() and not path.is_dir():
        raise BadInput("exists and is not a directory", file=path)
    if not directory and path.is_dir():
        raise BadInput("is a directory; a file is written here", file=path)
    ancestor = path.parent
    while not ancestor.exists() and ancestor != ancestor.parent:
        ancestor = ancestor.parent
    for where in [ancestor] + ([path] if path.is_dir() else []):
        if not where.is_dir():
            raise BadInput(f"cannot be written: {where} is not a directory", file=path)
        try:
            os.rmdir(tempfile.mkdtemp(prefix=".gemwb-probe-", dir=where))
        except OSError as exc:
            raise BadInput(f"cannot be written: {exc.strerror} in {where}", file=path) from None


@contextlib.contextmanager
def made_directory(path, *, keep_files: bool = False):
    """Make the directory ``path`` (and its missing parents) for the body to write into; if
    the body fails, remove what was made, so that a failed command leaves nothing
    half-written — unless ``keep_files`` and a file was written there already (a sweep's
    cache of finished points, which a rerun picks up). A directory that existed is left."""
    path = Path(path)
    first_new = None  # the outermost directory made here
    for d in [path, *path.absolute().parents]:
        if d.exists():
            break
        first_new = d
    path.mkdir(parents=True, exist_ok=True)
    try:
        yield path
    except BaseException:
        if first_new is not None:
            wrote = keep_files and any(p.is_file() for p in first_new.rglob("*"))
            if not wrote:
                shutil.rmtree(first_new, ignore_errors=True)
        raise


def write_run(out_dir, stages, contacts, meta: dict, files: dict | None = None) -> Path:
    """Write a complete run directory atomically; ``stages`` and ``contacts`` are DataFrames
    or mappings of column names to arrays, ``files`` maps names to Paths or text/bytes.
    An existing ``out_dir`` is replaced only if it is a run directory (:func:`is_run_dir`);
    whether replacing is wanted at all is the caller's decision (``gemwb run --overwrite``)."""
    out_dir = Path(out_dir).resolve()
    if out_dir.exists() and not is_run_dir(out_dir):
        from gem.core.errors import BadInput

        raise BadInput("exists and is not a run directory: not replaced", file=out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    stages, contacts = table_columns(stages), table_columns(contacts)
    empty = np.zeros(0, object)  # a table without rows: its header only
    if _n_rows(stages):
        stages = {c: stages[c] for c in stage_columns(stages)}
    else:
        stages = dict.fromkeys(stage_columns(stages), empty)
    if _n_rows(contacts):
        contacts = {c: contacts[c] for c in CONTACT_COLUMNS}
    else:
        contacts = dict.fromkeys(CONTACT_COLUMNS, empty)
    contacts, recording = select_contacts(stages, contacts, meta)
    if recording is not None:
        meta = dict(meta, contacts_recorded=recording)
    _check_finite(stages, "stages")
    _check_finite(contacts, "contacts")
    meta_text = meta_json_text(meta)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        (tmp / "stages.csv").write_text(stages_csv_text(stages), encoding="utf-8")
        write_contacts(contacts, tmp / CONTACTS_FILE)
        (tmp / "meta.json").write_text(meta_text)
        for name, content in (files or {}).items():
            target = tmp / name
            target.parent.mkdir(parents=True, exist_ok=True)
            if isinstance(content, Path):
                if content.is_dir():
                    shutil.copytree(content, target)
                else:
                    shutil.copyfile(content, target)
            elif isinstance(content, bytes):
                target.write_bytes(content)
            else:
                target.write_text(content)
        os.chmod(tmp, 0o755)
        if out_dir.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old.", dir=out_dir.parent))
            os.rename(out_dir, old / "x")
            os.rename(tmp, out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def recorded_stages(run: Run) -> set | None:
    """Stages whose contacts the run recorded, or None when it recorded every stage
    (runs written before ``output.contacts`` existed recorded every stage)."""
    rec = run.meta.get("contacts_recorded")
    if not rec or rec.get("all_stages", True):
        return None
    mask = recorded_stage_mask(rec["rule"], run.stages, int(run.meta["n_spheres"]))
    return set(run.stages["stage"].to_numpy(int)[mask].tolist())


def stage_counts(file) -> tuple[int, int]:
    """(stages, slip onsets) of a stages.csv that a run has just written, for a one-line
    summary (``gemwb run``): read with the csv module, since :func:`read_stages` imports
    pandas, and that alone was 0.2 s of a GEM run's command (docs/decisions.md §20)."""
    import csv

    with open(file, newline="", encoding="utf-8") as f:
        slips = [int(row["n_slip_onsets"]) for row in csv.DictReader(f)]
    return len(slips), sum(slips)


def read_run(path) -> Run:
    """Read a run directory back as DataFrames (``stages``, ``contacts``: read on first use)
    and a dict (``meta``)."""
    from gem.core.errors import BadInput

    path = Path(path)
    for name in ("stages.csv", "meta.json"):
        if not (path / name).is_file():
            raise BadInput(f"not a run directory: {name} missing", file=path)
    if contacts_file(path) is None:
        raise BadInput(
            f"not a run directory: {CONTACTS_FILE} (or {LEGACY_CONTACTS_FILE}) missing", file=path
        )
    stages = read_stages(path / "stages.csv")
    try:
        meta = json.loads((path / "meta.json").read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise BadInput(f"not valid JSON ({_first_line(exc)})", file=path / "meta.json") from None
    if not isinstance(meta, dict):
        raise BadInput("not a JSON object", file=path / "meta.json")
    return Run(path=path, stages=stages, contacts_data=None, meta=meta)
