"""Contact kinematics and forces for one trial configuration.

Paper eq. 1–6, docs/model.md §2–§4.

DOFs per sphere are ``(Δx, Δy, Δz, rΔωx, rΔωy, rΔωz)``: rotations scaled by the radius so
all six have length units. For a contact between A (id1) and B (id2), with the unit
normal n from A to B, the relative displacement of B's contact point against A's is

    Δd = (Δx_B − Δx_A) + n × Θ_A + n × Θ_B,      Θ = rΔω,

i.e. ``Δd = B q`` with ``B = [−I, N, I, N]`` and ``N v = n × v``: the paper's T_c written in
the global frame (its rows n, e_φ, e_θ are just a local basis of the same vector). The
force exerted by A on B is ``f = fn n + ft``, ``fn = kn·overlap`` and ``ft`` built
incrementally (``Δft = −kt Δd_t``), rotated with the contact frame, capped by Coulomb.
The generalised force on the particles is ``Bᵀ f`` (moments divided by r), which is why
the scaled DOFs make the stiffness ``Bᵀ D B`` symmetric in the elastic case.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from gem.core.summation import pairwise_sum


@dataclass
class ContactLaw:
    kn: float
    kt: float
    mu: float  # tan(friction angle)
    touch_tol: float  # relative gap still counted as touching


@dataclass
class ContactState:
    """Trial contact state of all candidate pairs (arrays over candidates)."""

    normal: np.ndarray  # (m,3) A→B
    branch: np.ndarray  # (m,3) x_B − x_A (reference branch in small-displacement mode)
    dist: np.ndarray  # (m,)
    overlap: np.ndarray  # (m,)
    active: np.ndarray  # (m,) bool: touching or overlapping (carries stiffness)
    fn: np.ndarray  # (m,)
    ft: np.ndarray  # (m,3) tangential force on B
    ft_trial: np.ndarray  # (m,3)
    sliding: np.ndarray  # (m,) bool (return mapping was active)
    slip: np.ndarray  # (m,) plastic slip length this stage
    D: np.ndarray  # (m,3,3) consistent tangent: d f / d Δd = −D
    geo: np.ndarray  # (m,) fn/dist: geometric (rotating-normal) stiffness on Δl

    @property
    def force(self) -> np.ndarray:
        return self.fn[:, None] * self.normal + self.ft


def evaluate(
    law: ContactLaw,
    pairs,
    radius,
    ref_pos,
    u,
    disp,
    theta,
    ft_old,
    n_old,
    *,
    small: bool,
    rotations: bool = True,
) -> ContactState:
    """Forces of all candidate pairs for a trial configuration.

    ref_pos: reference centres (N,3); u: displacement from the reference (N,3); disp:
    translation since the last equilibrium (N,3); theta: scaled rotation since then (N,3);
    ft_old, n_old: tangential force and normal at the last equilibrium. ``small``:
    small-displacement analysis — normals, branches and distances stay the reference
    ones and the overlap changes by −n·(u_B − u_A).

    The contact law itself is :func:`_contact_law`, one compiled loop over the pairs.
    """
    f64 = np.float64
    out = _contact_law(
        np.ascontiguousarray(pairs, np.int64),
        np.ascontiguousarray(radius, f64),
        np.ascontiguousarray(ref_pos, f64),
        np.ascontiguousarray(u, f64),
        np.ascontiguousarray(disp, f64),
        np.ascontiguousarray(theta, f64),
        np.ascontiguousarray(ft_old, f64),
        np.ascontiguousarray(n_old, f64),
        float(law.kn),
        float(law.kt),
        float(law.mu),
        float(law.touch_tol),
        bool(small),
        bool(rotations),
    )
    return ContactState(*out)


@njit(cache=True)
def _contact_law(
    pairs, radius, ref_pos, u, disp, theta, ft_old, n_old, kn, kt, mu, touch_tol, small, rotations
):
    """The contact law of :func:`evaluate`, pair by pair (returns the ContactState fields).

    Compiled because the arithmetic per contact is a few hundred flops: as whole-array
    numpy it cost ~0.5 ms per call at 300 contacts, almost all of it call overhead of some
    sixty small array operations (docs/decisions.md §6, "numba for the contact kernel").
    Every operation rounds as in that numpy code (dot products by :func:`_dot`), so the
    results are bit for bit the same. Open pairs get normal, branch, distance and overlap
    only; their forces, D and geo stay 0.
    """
    m = pairs.shape[0]
    normal = np.zeros((m, 3))
    branch = np.zeros((m, 3))
    dist = np.zeros(m)
    overlap = np.zeros(m)
    active = np.zeros(m, np.bool_)
    fn = np.zeros(m)
    ft = np.zeros((m, 3))
    ft_trial = np.zeros((m, 3))
    sliding = np.zeros(m, np.bool_)
    slip = np.zeros(m)
    D = np.zeros((m, 3, 3))
    geo = np.zeros(m)
    n = np.empty(3)
    fr = np.empty(3)
    that = np.empty(3)
    # components as scalars, not rows as array views: a view costs a reference count
    # each, and there were eight per contact (random141: the law 38 → 30 µs a call)
    for c in range(m):
        a, b = pairs[c, 0], pairs[c, 1]
        rsum = radius[a] + radius[b]
        l0x, l0y, l0z = (
            ref_pos[b, 0] - ref_pos[a, 0],
            ref_pos[b, 1] - ref_pos[a, 1],
            ref_pos[b, 2] - ref_pos[a, 2],
        )
        dux, duy, duz = u[b, 0] - u[a, 0], u[b, 1] - u[a, 1], u[b, 2] - u[a, 2]
        dist0 = np.sqrt(l0x * l0x + l0y * l0y + l0z * l0z)
        if small:
            branch[c, 0], branch[c, 1], branch[c, 2] = l0x, l0y, l0z
            n[0], n[1], n[2] = l0x / dist0, l0y / dist0, l0z / dist0
            overlap[c] = (rsum - dist0) - _dot3(n[0], n[1], n[2], dux, duy, duz)
            dist[c] = rsum - overlap[c]
        else:
            bx, by, bz = l0x + dux, l0y + duy, l0z + duz
            branch[c, 0], branch[c, 1], branch[c, 2] = bx, by, bz
            dist[c] = np.sqrt(bx * bx + by * by + bz * bz)
            n[0], n[1], n[2] = bx / dist[c], by / dist[c], bz / dist[c]
            # |l0 + du| − |l0| without cancellation: (2 l0·du + |du|²)/(|l| + |l0|)
            l0du = _dot3(l0x, l0y, l0z, dux, duy, duz)
            dudu = _dot3(dux, duy, duz, dux, duy, duz)
            overlap[c] = (rsum - dist0) - (2.0 * l0du + dudu) / (dist[c] + dist0)
        nx, ny, nz = n[0], n[1], n[2]
        normal[c, 0], normal[c, 1], normal[c, 2] = nx, ny, nz
        active[c] = overlap[c] >= -touch_tol * rsum
        if not active[c]:
            continue  # open: no force, no stiffness (D, geo, ft stay 0)
        fn[c] = kn * max(overlap[c], 0.0)

        # relative displacement of the contact points, Δd = Δx_B − Δx_A + n × (Θ_A + Θ_B)
        ddx, ddy, ddz = disp[b, 0] - disp[a, 0], disp[b, 1] - disp[a, 1], disp[b, 2] - disp[a, 2]
        tax, tay, taz = theta[a, 0], theta[a, 1], theta[a, 2]
        tbx, tby, tbz = theta[b, 0], theta[b, 1], theta[b, 2]
        if rotations:
            ddx = ddx + (ny * taz - nz * tay) + (ny * tbz - nz * tby)
            ddy = ddy + (nz * tax - nx * taz) + (nz * tbx - nx * tbz)
            ddz = ddz + (nx * tay - ny * tax) + (nx * tby - ny * tbx)
        ndd = _dot3(nx, ny, nz, ddx, ddy, ddz)

        # the old tangential force carried with the contact frame
        fr[0], fr[1], fr[2] = ft_old[c, 0], ft_old[c, 1], ft_old[c, 2]
        if not small:
            _rotate_between(fr, n_old[c, 0], n_old[c, 1], n_old[c, 2], nx, ny, nz)
            if rotations:
                # twist of the contact frame about n by the mean spin of the two spheres
                spin = 0.5 * (
                    _dot3(tax, tay, taz, nx, ny, nz) / radius[a]
                    + _dot3(tbx, tby, tbz, nx, ny, nz) / radius[b]
                )
                _rodrigues(fr, nx, ny, nz, np.cos(spin), np.sin(spin))
            nfr = _dot3(nx, ny, nz, fr[0], fr[1], fr[2])
            fr[0], fr[1], fr[2] = fr[0] - nx * nfr, fr[1] - ny * nfr, fr[2] - nz * nfr

        # elastic predictor Δft = −kt Δd_t, then the Coulomb corrector |ft| ≤ μ fn
        trx, try_, trz = (
            fr[0] - kt * (ddx - nx * ndd),
            fr[1] - kt * (ddy - ny * ndd),
            fr[2] - kt * (ddz - nz * ndd),
        )
        ft_trial[c, 0], ft_trial[c, 1], ft_trial[c, 2] = trx, try_, trz
        trial_norm = np.sqrt(trx * trx + try_ * try_ + trz * trz)
        limit = mu * fn[c]
        slides = trial_norm > limit
        scale = limit / trial_norm if slides and trial_norm > 0 else 1.0
        ft[c, 0], ft[c, 1], ft[c, 2] = trx * scale, try_ * scale, trz * scale
        if slides and kt > 0:
            slip[c] = (trial_norm - limit) / kt

        # consistent tangent D (df = −D Δd): normal kn n nᵀ; sticking kt P; sliding loses
        # the tangential stiffness along the slip direction and couples ft to fn through μ.
        # Touching but unloaded contacts (fn = 0) "slide" at any tangential trial; their
        # consistent tangent would drop kt and leave rotations without stiffness on the
        # very first iteration from the stress-free state. Use the sticking tangent there:
        # only Newton's path changes, the residual (and so the equilibrium) stays exact.
        if slides and fn[c] > 0:
            sliding[c] = True
            ratio = limit / trial_norm if trial_norm > 0 else 0.0
            that[0] = trx / trial_norm if trial_norm > 0 else 0.0
            that[1] = try_ / trial_norm if trial_norm > 0 else 0.0
            that[2] = trz / trial_norm if trial_norm > 0 else 0.0
            for i in range(3):
                for j in range(3):
                    P = (1.0 if i == j else 0.0) - n[i] * n[j]
                    D[c, i, j] = (
                        kn * n[i] * n[j]
                        + mu * kn * that[i] * n[j]
                        + kt * ratio * (P - that[i] * that[j])
                    )
        else:
            for i in range(3):
                for j in range(3):
                    P = (1.0 if i == j else 0.0) - n[i] * n[j]
                    D[c, i, j] = kn * n[i] * n[j] + kt * P
        if not small:
            geo[c] = fn[c] / dist[c]  # rotating-normal stiffness (none in small geometry)
    return normal, branch, dist, overlap, active, fn, ft, ft_trial, sliding, slip, D, geo


def spring_tangent(cs: ContactState, kn: float, kt) -> ContactState:
    """``cs`` with the tangent of its springs as if none slid: D = kn n n + kt (I − n n)
    (``kt`` a scalar or one value per contact), 0 on contacts that do not touch."""
    nn = cs.normal[:, :, None] * cs.normal[:, None, :]
    kt = np.broadcast_to(np.asarray(kt, float), cs.fn.shape)
    D = kn * nn + kt[:, None, None] * (np.eye(3)[None] - nn)
    D[~cs.active] = 0.0
    return ContactState(**{**cs.__dict__, "D": D})


@njit(cache=True, inline="always")
def _rotate_to(v, a, b):
    """In place: rotate v by the smallest rotation taking unit a onto unit b — how a DEM
    code carries the tangential force with a rotating contact frame (for a ⟂ v it keeps
    |v| and makes v ⟂ b)."""
    _rotate_between(v, a[0], a[1], a[2], b[0], b[1], b[2])


@njit(cache=True, inline="always")
def _rotate_between(v, a0, a1, a2, b0, b1, b2):
    """:func:`_rotate_to` with a and b given by their components."""
    x0, x1, x2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    s = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
    if s > 1e-300:
        c = _dot3(a0, a1, a2, b0, b1, b2)
        _rodrigues(v, x0 / s, x1 / s, x2 / s, c, s)


@njit(cache=True, inline="always")
def _rodrigues(v, u0, u1, u2, c, s):
    """In place: v c + (u × v) s + u (u·v)(1 − c) for the unit axis u."""
    v0, v1, v2 = v[0], v[1], v[2]
    uv = (u0 * v0 + u2 * v2) + u1 * v1  # as _dot
    v[0] = v0 * c + (u1 * v2 - u2 * v1) * s + u0 * uv * (1.0 - c)
    v[1] = v1 * c + (u2 * v0 - u0 * v2) * s + u1 * uv * (1.0 - c)
    v[2] = v2 * c + (u0 * v1 - u1 * v0) * s + u2 * uv * (1.0 - c)


@njit(cache=True, inline="always")
def _dot(a, b):
    """a·b of two 3-vectors, summed as ``np.einsum("ij,ij->i")`` sums them here (SIMD
    lanes: (a0 b0 + a2 b2) + a1 b1), the vectorised code the reference runs were made with.
    Not cosmetic: fcc14's symmetric contacts reach the Coulomb limit together, and with the
    plain left-to-right sum their last-bit differences change which of them slide first
    (make verify: slip groups and strains of fcc14 beyond the round-off tolerances).
    Norms stay left to right, as np.linalg.norm sums them."""
    return _dot3(a[0], a[1], a[2], b[0], b[1], b[2])


@njit(cache=True, inline="always")
def _dot3(a0, a1, a2, b0, b1, b2):
    """:func:`_dot` of two 3-vectors given by their components."""
    return (a0 * b0 + a2 * b2) + a1 * b1


@njit(cache=True)
def mean_loaded_force(fn, normal, ft):
    """(mean |fn n + ft| over the contacts with fn > 0, their number); the mean rounds as
    np.mean(np.linalg.norm(force[loaded], axis=1)) does, and is 0 without a loaded one."""
    m = fn.shape[0]
    loaded = np.empty(m)
    count = 0
    for c in range(m):
        if fn[c] > 0:
            f0 = fn[c] * normal[c, 0] + ft[c, 0]
            f1 = fn[c] * normal[c, 1] + ft[c, 1]
            f2 = fn[c] * normal[c, 2] + ft[c, 2]
            loaded[count] = np.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
            count += 1
    if count == 0:
        return 0.0, 0
    return pairwise_sum(loaded[:count]) / count, count


@njit(cache=True)
def slip_turn(ft_before, n_before, normal, ft, fn, sliding, small):
    """Largest angle between a sliding contact's tangential force before (carried to its
    current frame) and now, weighted by min(1, |ft| / mean force of the loaded contacts)
    (gem.solver.path.slip_turn says why). Arrays over the current candidate list."""
    mean_force, count = mean_loaded_force(fn, normal, ft)
    if count == 0:
        return 0.0
    worst = 0.0
    v = np.empty(3)
    for c in range(fn.shape[0]):
        if not sliding[c]:
            continue
        for i in range(3):
            v[i] = ft_before[c, i]
        if not small:
            _rotate_to(v, n_before[c], normal[c])
        b = ft[c]
        na = np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        nb = np.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
        if na > 0 and nb > 0:
            cos = min(1.0, max(-1.0, _dot(v, b) / (na * nb)))
            angle = min(1.0, nb / mean_force) * np.arccos(cos)
            if angle > worst:
                worst = angle
    return worst
