"""``gemwb tradeoff`` end to end on a tiny scene (issue 11, defect 1).

Problem: the trade-off sweep of a 7-sphere cage (one internal sphere between six
boundary spheres, 4 shear stages) on GEM only. Every setting converges, so no run
carries an ``error_note``; before the fix the README table selected that column
anyway and the command died with ``KeyError: "['error_note'] not in index"``.
Answer: exit 0, runs.csv with one row per setting and a README whose run table has an
empty note column rendered as "—".
"""

from __future__ import annotations

import pandas as pd

from conftest import rotated_octahedron, write_scene
from gem.cli import main


def test_tradeoff_gem_only_all_settings_converge(tmp_path):
    scene = write_scene(tmp_path, rotated_octahedron(), max_stages=4, increment=0.05)
    out = tmp_path / "tradeoff"
    rc = main(["tradeoff", str(scene), "--engines", "gem", "-o", str(out), "--workers", "2"])
    assert rc == 0
    runs = pd.read_csv(out / "runs.csv")
    assert set(runs["engine"]) == {"gem"}
    assert (runs["status"] == "ok").all()
    # the reference check, 6 increments, 4 Newton tolerances, 4 path tolerances besides the
    # default, x4 with whole stages, small geometry, contact events located (as shipped, x4,
    # x4 with whole stages) and the consolidation increment x4 (21); then both increments
    # x4, x8 ... x128, each at the default and at 5 coarse path tolerances, and at those 5
    # with the Newton tolerance 1e-4 and 1e-6 (6 x 16)
    assert len(runs) == 21 + 6 * (1 + 5 + 2 * 5)
    readme = (out / "README.md").read_text()
    assert "## Every run" in readme and "error_note" in readme
    assert "nan" not in readme.lower().replace("nanosec", "")


def test_shipped_settings_ratio_takes_the_fastest_dem_engine():
    """Problem: one scene's cells, GEM's increment ×1 (2 s) and both DEM engines' defaults
    (YADE 30 s, LIGGGHTS 20 s), among other settings of each. Answer: GEM : DEM = 2/20
    against LIGGGHTS, with each side's own error; a scene without a DEM default is left
    out."""
    from gem.studies.tradeoff import ERROR, shipped

    cells = [
        ("a", "gem", "increment", "×1", 2.0, 1e-6),
        ("a", "gem", "increment", "×4", 0.5, 1e-5),
        ("a", "yade", "default", "default", 30.0, 1e-4),
        ("a", "liggghts", "default", "default", 20.0, 2e-4),
        ("a", "liggghts", "timestep_factor", "0.4", 10.0, 3e-4),
        ("b", "gem", "increment", "×1", 1.0, 1e-6),
    ]
    df = pd.DataFrame(cells, columns=["scene", "engine", "knob", "value", "wall_s", ERROR])
    df["status"] = "ok"
    got = shipped(df)
    assert got["scene"].tolist() == ["a"]
    row = got.iloc[0]
    assert row["fastest DEM"] == "liggghts" and row["DEM wall s"] == 20.0
    assert row["GEM : DEM"] == 0.1 and row["GEM error"] == 1e-6 and row["DEM error"] == 2e-4
