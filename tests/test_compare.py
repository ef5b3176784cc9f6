"""gemwb compare (gem.compare.metrics, gem.report.figures): issue 6 items 1, 2, 6.

The GEM runs are fcc14, μσ = −1, cut at loading.max_stages = 40 (84 consolidation + 40
shear stages, the first slip group at stage 108 inside): about one second each.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from gem import cli
from gem.compare.metrics import compare_runs
from gem.compare.tolerances import load_tolerances
from gem.core.errors import BadInput
from gem.core.records import CONTACT_COLUMNS, STAGE_COLUMNS
from gem.core.rundir import read_run, write_run

ROOT = Path(__file__).resolve().parents[1]
FCC14 = ROOT / "reference_runs" / "scenes" / "fcc14.toml"
SHORT = ["--set", "loading.mu_sigma=-1", "--set", "loading.max_stages=40"]


def gem_run(out: Path, *extra) -> Path:
    assert cli.main(["run", str(FCC14), *SHORT, *extra, "-o", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("runs")
    return {
        "base": gem_run(d / "base"),
        "kn": gem_run(d / "kn", "--set", "contact.kn=156.42"),
    }


def is_difference(metric: str) -> bool:
    return any(t in metric for t in ("_abs_", "_rel_", "_diff", "only_"))


def test_self_comparison_is_exactly_zero(runs, tmp_path, capsys):
    """Problem: compare the fcc14 GEM run with itself (`gemwb compare A A`).
    Answer: exit 0; every difference metric (strain abs/rel RMS and max in both parts,
    first-slip stage/ratio, slip groups, onset differences, end of path) is exactly 0, the
    onset matched fraction and the Jaccard overlaps exactly 1; metrics.csv, report.md
    (with PASS) and the figures are written."""
    out = tmp_path / "rep"
    rc = cli.main(["compare", str(runs["base"]), str(runs["base"]), "-o", str(out)])
    assert rc == 0, capsys.readouterr().out
    m = pd.read_csv(out / "metrics.csv", keep_default_na=False)
    other = m[m["run"] == "base#2"]
    diffs = other[other["metric"].map(is_difference)]
    assert len(diffs) >= 40
    assert (diffs["value"].astype(float) == 0.0).all(), diffs[diffs["value"].astype(float) != 0]
    for metric in ("onset_matched_fraction", "jaccard_mean", "jaccard_min", "end_reason_same"):
        assert float(other.loc[other["metric"] == metric, "value"].iloc[0]) == 1.0
    assert set(m.loc[m["passed"] != "", "passed"]) == {"PASS"}
    text = (out / "report.md").read_text()
    assert "**PASS**" in text and "fig3.png" in text and "differences.png" in text
    assert (out / "fig3.png").stat().st_size > 0 and (out / "differences.png").stat().st_size > 0


def test_kn_ten_percent_higher_fails_and_names_the_metric(runs, tmp_path, capsys):
    """Problem: fcc14 GEM run against the same with kn 10 % higher (156.42 instead of 142.2,
    kt unchanged), committed gem_vs_gem tolerances (1e-9 relative).
    Answer: exit 1 naming `pre_slip ex_rel_max`. Expected value: in the isolated FCC cell
    under isotropic stress each face sphere is held out of the face plane by its four
    corner contacts' tangential springs, which gives
    σ·V = kn·ε·d²·(8 + 4·kt/(kn + kt)), so εx(kn·1.1)/εx(kn) =
    (8 + 4·0.7/1.7) / (1.1·(8 + 4·0.7/1.8)) = 0.917796 and ex_rel_max (the largest
    pre-slip εx is at the end of consolidation) = 0.082204 — not 1 − 1/1.1 = 0.0909, which
    needs kt scaled too (next test). Updated geometry shifts it by ~4e-5. The first slip
    moves from stage 108 to 110 (kt/kn changes the force distribution)."""
    rc = cli.main(["compare", str(runs["base"]), str(runs["kn"]), "-o", str(tmp_path / "rep")])
    out = capsys.readouterr().out
    assert rc == 1
    assert "pre_slip ex_rel_max" in out and "FAIL" in out
    c = compare_runs([read_run(runs["base"]), read_run(runs["kn"])])
    kn, kt = 142.2, 99.54
    expected = 1 - (8 + 4 * kt / (kn + kt)) / (1.1 * (8 + 4 * kt / (1.1 * kn + kt)))
    assert expected == pytest.approx(0.082204, abs=1e-6)
    assert c.value("ex_rel_max", "kn", "pre_slip") == pytest.approx(expected, abs=2e-4)
    assert c.value("first_slip_stage", "kn") == 110 and c.value("first_slip_stage", "base") == 108
    assert any("pre_slip ex_rel_max" in f for f in c.failures)
    assert "FAIL" in (tmp_path / "rep" / "report.md").read_text()


def test_kn_and_kt_ten_percent_higher_scale_strains_by_one_over_1_1(runs, tmp_path):
    """Problem: fcc14 GEM run against the same with kn and kt both 10 % higher.
    Answer: with linear springs the pre-slip problem is linear in 1/k, so every pre-slip
    strain scales by 1/1.1: relative difference 1 − 1/1.1 = 0.090909 for εx, εy, εz, εv and
    γoct (to ~1e-4: updated geometry); the first slip (a force-ratio criterion) stays at
    stage 108."""
    other = gem_run(tmp_path / "knkt", "--set", "contact.kn=156.42", "--set", "contact.kt=109.494")
    c = compare_runs([read_run(runs["base"]), read_run(other)])
    for q in ("gamma_oct", "ex", "ey", "ez", "eps_v"):
        assert c.value(f"{q}_rel_max", "knkt", "pre_slip") == pytest.approx(1 - 1 / 1.1, abs=1e-4)
    assert c.value("first_slip_stage_diff", "knkt") == 0
    assert not c.passed


def test_different_scenes_are_refused(runs, tmp_path, capsys):
    """Problem: compare fcc14 μσ = −1 with fcc14 μσ = 0 (another load path: other targets).
    Answer: exit 2, one line naming the run directory and the key
    meta.scene.loading.mu_sigma; no report is written."""
    other = gem_run(
        tmp_path / "mu0", "--set", "loading.mu_sigma=0", "--set", "loading.max_stages=2"
    )
    rc = cli.main(["compare", str(runs["base"]), str(other), "-o", str(tmp_path / "rep")])
    err = capsys.readouterr().err
    assert rc == 2
    assert "meta.scene.loading.mu_sigma" in err and str(other) in err and "Traceback" not in err
    assert not (tmp_path / "rep").exists()


# ----------------------------------------------------------------- hand-made run directories

TAN = math.tan(math.radians(25.0))


def handmade(
    path: Path,
    sliding: dict,
    *,
    name="toy",
    packing: Path,
    ratio_step=0.1,
    targets=None,
    reverse=(),
) -> Path:
    """A 4-stage run directory: ``sliding`` maps stage -> list of (id1, id2) pairs sliding;
    all five pairs are in contact at every stage; pairs in ``reverse`` are written (id2, id1)."""
    pairs = [(0, 1), (0, 2), (1, 2), (2, 3), (3, 4)]
    rows, cts, prev = [], [], set()
    for k in range(1, 5):
        now = {tuple(sorted(p)) for p in sliding.get(k, [])}
        t = (targets or {}).get(k, (1.0, 1.0, 1.0 + 0.1 * k))
        row = {c: 0.0 for c in STAGE_COLUMNS if c != "effort"}
        row.update(
            stage=k,
            phase="shear",
            target_sx=t[0],
            target_sy=t[1],
            target_sz=t[2],
            sx=t[0],
            sy=t[1],
            sz=t[2],
            ex=1e-4 * k,
            ey=1e-4 * k,
            ez=2e-4 * k,
            p=1.0,
            tau_oct=ratio_step * k,
            stress_ratio=ratio_step * k,
            gamma_oct=1e-5 * k,
            eps_v=4e-4 * k,
            mu_sigma=-1.0,
            n_contacts=len(pairs),
            n_sliding=len(now),
            n_slip_onsets=len(now - prev),
            converged=1,
            iterations=3,
            residual=1e-12,
            wall_s=0.1 * k,
            volume=1.0,
        )
        rows.append(row)
        for a, b in pairs:
            slide = (a, b) in now
            i1, i2 = (b, a) if (a, b) in reverse else (a, b)
            cts.append(
                dict(
                    stage=k,
                    id1=i1,
                    id2=i2,
                    fn=1.0,
                    ft=TAN if slide else 0.1,
                    overlap=1e-3,
                    sliding=int(slide),
                    nx=1.0,
                    ny=0.0,
                    nz=0.0,
                    fx=1.0,
                    fy=0.0,
                    fz=0.0,
                    lx=1.0,
                    ly=0.0,
                    lz=0.0,
                )
            )
        prev = now
    meta = {
        "engine": "gem",
        "engine_version": "hand-made",
        "end_reason": "max_stages",
        "end_detail": "",
        "wall_s": 0.4,
        "scene": {
            "name": name,
            "packing": {"file": packing.name, "resolved_path": str(packing)},
            "contact": {"kn": 1.0, "kt": 0.7, "friction_deg": 25.0},
            "loading": {
                "p0": 1.0,
                "iso_increment": 0.5,
                "path": "triaxial",
                "increment": 0.1,
                "max_stages": 4,
            },
        },
    }
    return write_run(path, pd.DataFrame(rows), pd.DataFrame(cts)[CONTACT_COLUMNS], meta)


@pytest.fixture
def packing(tmp_path):
    p = tmp_path / "toy.csv"
    p.write_text("id,x,y,z,radius,role\n0,0,0,0,1,internal\n")
    return p


REF_SLIDING = {2: [(0, 1), (0, 2)], 3: [(0, 1), (0, 2), (1, 2)], 4: [(0, 1), (1, 2), (2, 3)]}
RUN_SLIDING = {3: [(0, 1), (0, 2)], 4: [(0, 1), (0, 2), (1, 2), (3, 4)]}


def test_slip_onset_matching_on_handmade_runs(tmp_path, packing):
    """Problem: two hand-made 4-stage runs of 5 contacts (sphere pairs). Reference sliding
    sets: stage 2 {01, 02}, stage 3 {01, 02, 12}, stage 4 {01, 12, 23}; run: stage 3
    {01, 02}, stage 4 {01, 02, 12, 34}, with pair 12 written as (2, 1) in the run.
    Answer: onsets ref 01:2 02:2 12:3 23:4, run 01:3 02:3 12:4 34:4 → 3 of 5 pairs matched
    (0.6), each 1 stage late (mean = max = 1), one pair only in each run; first slip stage
    2 vs 3 (diff +1) at τoct/p 0.2 vs 0.3 (rel. diff +0.5); slip groups ref [2:2], run
    [3:2, 4:2] (count diff +1, first groups 1 stage apart, same size); Jaccard per stage
    2: 0, 3: 2/3, 4: 2/5 (stage 1: both empty, not counted) → mean 16/45 = 0.35556,
    min 0."""
    ref = read_run(handmade(tmp_path / "ref", REF_SLIDING, packing=packing))
    run = read_run(handmade(tmp_path / "run", RUN_SLIDING, packing=packing, reverse=[(1, 2)]))
    assert 2 in set(
        run.contacts["id1"][run.contacts["id2"] == 1]
    )  # the reversed pair is really there
    c = compare_runs([ref, run], tolerances={})
    v = lambda m: c.value(m, "run")  # noqa: E731
    assert v("onset_matched_fraction") == pytest.approx(0.6)
    assert v("onset_diff_mean") == 1 and v("onset_diff_max") == 1
    assert v("onset_only_reference") == 1 and v("onset_only_run") == 1
    assert (
        v("first_slip_stage") == 3
        and c.value("first_slip_stage", "ref") == 2
        and v("first_slip_stage_diff") == 1
    )
    assert v("first_slip_ratio_rel_diff") == pytest.approx(0.5)
    assert v("slip_groups") == 2 and c.value("slip_groups", "ref") == 1
    assert (
        v("slip_groups_count_diff") == 1
        and v("slip_group_stage_diff_max") == 1
        and v("slip_group_size_diff_max") == 0
    )
    assert v("jaccard_mean") == pytest.approx(16 / 45) and v("jaccard_min") == 0
    ot = c.onsets["run"].set_index(["id1", "id2"])
    assert ot.loc[(1, 2), "onset_ref"] == 3 and ot.loc[(1, 2), "onset_run"] == 4
    assert ot.loc[(2, 3), "onset_run"] == -1 and ot.loc[(3, 4), "onset_ref"] == -1
    assert c.pre_slip_end == 2
    assert not c.warnings  # n_slip_onsets in stages.csv agrees with the contacts


def test_handmade_runs_of_another_scene_or_packing_or_targets_are_refused(
    tmp_path, packing, capsys
):
    """Problem: (a) a run whose meta scene name is "other"; (b) a run of the same scene
    name whose packing file has different content; (c) a run whose stage-3 target σz is
    1.3 + 1e-6 instead of 1.3. Answer: each is refused with BadInput (CLI exit 2) naming
    meta.scene.name, meta.scene.packing and `stages.csv target_sz` respectively."""
    ref = handmade(tmp_path / "ref", REF_SLIDING, packing=packing)
    other = handmade(tmp_path / "other", REF_SLIDING, packing=packing, name="other")
    pk2 = tmp_path / "toy2.csv"
    pk2.write_text("id,x,y,z,radius,role\n0,0,0,0,2,internal\n")
    other_pk = handmade(tmp_path / "otherpk", REF_SLIDING, packing=pk2)
    shifted = handmade(
        tmp_path / "shifted", REF_SLIDING, packing=packing, targets={3: (1.0, 1.0, 1.3 + 1e-6)}
    )
    for path, key in (
        (other, "meta.scene.name"),
        (other_pk, "meta.scene.packing"),
        (shifted, "stages.csv target_sz"),
    ):
        with pytest.raises(BadInput, match=key.replace(".", r"\.")):
            compare_runs([read_run(ref), read_run(path)], tolerances={})
        assert cli.main(["compare", str(ref), str(path)]) == 2
        assert key in capsys.readouterr().err


def test_committed_tolerance_file_is_complete():
    """Problem: load gem/compare/tolerances.toml. Answer: it parses; gem_vs_gem bounds
    the pre-slip relative strain differences by 1e-9 and dem_vs_gem the first-slip stage
    difference by 1 increment; every entry carries a justification (load_tolerances
    refuses an entry without one) and, now that the DEM bounds were set from measured runs,
    none is marked provisional and each quotes its measurement."""
    t = load_tolerances()
    assert t["gem_vs_gem"]["pre_slip"]["*_rel_max"]["max"] == 1e-9
    assert t["dem_vs_gem"]["slip"]["first_slip_stage_diff"]["max"] == 1
    for part, entries in t["dem_vs_gem"].items():
        if isinstance(entries, dict):
            assert not any(e.get("provisional") for e in entries.values()), part
            assert all("measured" in e["justification"] for e in entries.values()), part


def test_tolerance_without_justification_is_bad_input(tmp_path):
    """Problem: a tolerance file with `ex_rel_max = { max = 0.1 }` and no justification.
    Answer: BadInput naming the key gem_vs_gem.pre_slip.ex_rel_max."""
    f = tmp_path / "t.toml"
    f.write_text("[gem_vs_gem.pre_slip]\nex_rel_max = { max = 0.1 }\n")
    with pytest.raises(BadInput, match=r"gem_vs_gem\.pre_slip\.ex_rel_max"):
        load_tolerances(f)


def test_figure_functions_return_figures(runs):
    """Problem: call plot_fig3, plot_fig4, plot_fig5 on the fcc14 run and plot_differences
    on a comparison of it with itself. Answer: each returns a matplotlib Figure whose first
    axes carry the paper's axis labels (τoct/p, σz; γoct labelled as the paper's eq. 14)."""
    from matplotlib.figure import Figure

    from gem.report import figures as report

    r = read_run(runs["base"])
    f3, f4, f5 = report.plot_fig3([r]), report.plot_fig4([r]), report.plot_fig5([r])
    assert all(isinstance(f, Figure) for f in (f3, f4, f5))
    assert f3.axes[0].get_ylabel() == "τoct / p" and "eq. 14" in f3.axes[0].get_xlabel()
    assert f4.axes[0].get_ylabel().startswith("σz") and f5.axes[0].get_ylabel().startswith("σz")
    fd = report.plot_differences(compare_runs([r, r], tolerances={}))
    assert isinstance(fd, Figure) and len(fd.axes) == 3
    assert np.isfinite(f3.axes[0].get_xlim()).all()
