"""The trade-off error metric measures a method's error, not interpolation error.

Problem: a reference path sampled every Δσ = 0.01 and a coarse run sampled every 0.04 on
the same curve γ(σz) = (σz − 1)^4 (a strain that accelerates, as near a peak). The coarse
run is exact at its own stages, so its error is 0 — the old metric interpolated the
*coarse* run linearly on the reference's grid and reported its chord error instead
(≈ 1.6e-2 of the reference's max here). A run off the curve by a known δ at one stage
reports exactly δ / max γ.
"""

from __future__ import annotations

import numpy as np
import pytest

from gem.studies.tradeoff import errors


def _rec(sz):
    sz = np.asarray(sz, float)
    g = (sz - 1.0) ** 4
    return {
        "status": "ok",
        "stages": {
            "phase": ["shear"] * len(sz),
            "target_sz": sz,
            "gamma_oct": g,
            "eps_v": 0.5 * g,
            "n_sliding": np.zeros(len(sz), int),
            "stress_ratio": sz,
        },
    }


def test_exact_run_at_its_own_stages_has_no_error():
    ref = _rec(1.0 + 0.01 * np.arange(101))
    coarse = _rec(1.0 + 0.04 * np.arange(26))
    e = errors(coarse, ref)
    assert e["gamma_oct_rel_max"] == pytest.approx(0.0, abs=1e-14)
    assert e["eps_v_rel_max"] == pytest.approx(0.0, abs=1e-14)


def test_an_offset_at_one_stage_is_reported_exactly():
    ref = _rec(1.0 + 0.01 * np.arange(101))
    coarse = _rec(1.0 + 0.04 * np.arange(26))
    coarse["stages"]["gamma_oct"] = coarse["stages"]["gamma_oct"].copy()
    coarse["stages"]["gamma_oct"][10] += 1e-3
    e = errors(coarse, ref)
    assert e["gamma_oct_rel_max"] == pytest.approx(1e-3 / 1.0, rel=1e-9)
