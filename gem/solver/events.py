"""Contact-status events inside a step: where a pair starts or stops sliding, opens or closes.

Plain functions over the contact arrays (no solve): a pair's change of status, a signed
margin that is positive while it keeps that status and crosses zero where
it changes, and the next fraction of the step to try when locating the first change
(gem.solver.path.locate_event solves the step to that fraction; docs/model.md, "Contact
events inside a step").

A state reached from the start of a step carries the elastic trial force from the start
(``ContactState.ft_trial``), so one margin serves both ways across the Coulomb cone:
|ft_trial| − μ fn is positive while a sliding pair keeps sliding, and negative while a
sticking pair keeps sticking.
"""

from __future__ import annotations

import numpy as np

from gem.solver.kinematics import ContactLaw, ContactState


def changed(cs: ContactState, active0, sliding0) -> np.ndarray:
    """Pairs whose status in ``cs`` (open, sticking, sliding) is not the one at the start."""
    return (cs.active != active0) | (cs.active & (cs.sliding != sliding0))


def margins(law: ContactLaw, radius, pairs, cs: ContactState, active0, sliding0) -> np.ndarray:
    """Signed margin (a force) of each pair's start status in ``cs``: positive while the pair
    keeps the status it had at the start, zero where it changes.

    - open at the start: kn × the gap beyond the touching distance (closing at 0);
    - touching: the least of kn × the overlap beyond it (opening at 0) and, across the
      Coulomb cone, μ fn − |ft_trial| if it stuck (slip onset at 0) or |ft_trial| − μ fn
      if it slid (sticking again at 0)."""
    reach = law.touch_tol * (radius[pairs[:, 0]] + radius[pairs[:, 1]])
    touch = law.kn * (cs.overlap + reach)
    cone = np.sqrt(np.einsum("ij,ij->i", cs.ft_trial, cs.ft_trial)) - law.mu * cs.fn
    return np.where(active0, np.minimum(touch, np.where(sliding0, cone, -cone)), -touch)


def chord_fraction(m_0, m_b, b: float, crossing) -> float:
    """The earliest zero of the crossing pairs' margins on the chords from the start (``m_0``)
    to a fraction ``b`` after the change (``m_b``): all there is before a point inside the
    step is known to precede the change."""
    m0, mb = m_0[crossing], m_b[crossing]
    with np.errstate(divide="ignore", invalid="ignore"):
        f = np.where(m0 > mb, b * m0 / (m0 - mb), 0.5 * b)
    return float(np.min(f)) if len(f) else 0.5 * b


def predicted_fraction(law: ContactLaw, radius, pairs, s1, f1, s2, f2, active0, which):
    """The earliest fraction after ``f2`` at which a pair of ``which`` changes status, with its
    overlap, fn and trial force extrapolated along the straight line through two states
    before the change, ``s1`` at fraction ``f1`` and ``s2`` at ``f2`` > ``f1``: exact where
    that regime is linear (small-displacement mode, fixed statuses), a secant step where it
    is smooth. The gap crosses zero linearly; the trial force meets the cone where
    |P + f Q|² = μ² (p + f q)², a quadratic in f. inf if none is predicted."""
    idx = np.flatnonzero(which)
    if not len(idx) or not f2 > f1:
        return np.inf
    a, h = f2, f2 - f1
    reach = law.touch_tol * (radius[pairs[idx, 0]] + radius[pairs[idx, 1]])
    g1, g2 = s1.overlap[idx] + reach, s2.overlap[idx] + reach
    Q = (s2.ft_trial[idx] - s1.ft_trial[idx]) / h
    P = s2.ft_trial[idx] - a * Q  # the line's value at f = 0
    q = (s2.fn[idx] - s1.fn[idx]) / h
    p = s2.fn[idx] - a * q
    mu2 = law.mu * law.mu
    A = np.einsum("ij,ij->i", Q, Q) - mu2 * q * q
    B = 2.0 * (np.einsum("ij,ij->i", P, Q) - mu2 * p * q)
    C = np.einsum("ij,ij->i", P, P) - mu2 * p * p
    with np.errstate(divide="ignore", invalid="ignore"):
        gap = np.where(g1 != g2, a + h * g2 / (g1 - g2), np.inf)
        root = np.sqrt(np.maximum(B * B - 4.0 * A * C, 0.0))
        linear = np.where(B != 0.0, -C / B, np.inf)
        # both roots of the quadratic without cancellation; a vanishing A leaves the linear
        small_a = np.abs(A) <= 1e-12 * (np.abs(B) + np.abs(C) / max(a, 1e-300))
        q1 = -0.5 * (B + np.copysign(root, B))
        r1 = np.where(small_a, linear, q1 / A)
        r2 = np.where(small_a, linear, C / q1)
        real = small_a | (B * B - 4.0 * A * C >= 0.0)
    candidates = [np.where(np.isfinite(gap) & (gap > a), gap, np.inf)]
    for r in (r1, r2):
        candidates.append(np.where(active0[idx] & real & np.isfinite(r) & (r > a), r, np.inf))
    return float(np.min(np.minimum.reduce(candidates)))
