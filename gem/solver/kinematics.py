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


def skew(n: np.ndarray) -> np.ndarray:
    """(m,3) → (m,3,3) with skew(n) @ v = n × v."""
    m = len(n)
    s = np.zeros((m, 3, 3))
    s[:, 0, 1], s[:, 0, 2] = -n[:, 2], n[:, 1]
    s[:, 1, 0], s[:, 1, 2] = n[:, 2], -n[:, 0]
    s[:, 2, 0], s[:, 2, 1] = -n[:, 1], n[:, 0]
    return s


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a × b of (m,3) arrays (np.cross costs ~10x more per call at small m)."""
    out = np.empty((len(a), 3))
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def rotate_to(v: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotate vectors v by the smallest rotation taking unit a onto unit b (row-wise).

    This is how a DEM code carries the tangential force with a rotating contact frame;
    for a ⟂ v it keeps |v| and makes v ⟂ b.
    """
    axis = cross(a, b)
    s = np.linalg.norm(axis, axis=1)
    c = np.einsum("ij,ij->i", a, b)
    out = v.copy()
    k = s > 1e-300
    if k.any():
        u = axis[k] / s[k, None]
        vk = v[k]
        out[k] = (
            vk * c[k, None]
            + cross(u, vk) * s[k, None]
            + u * np.einsum("ij,ij->i", u, vk)[:, None] * (1.0 - c[k, None])
        )
    return out


def rotate_about(v: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues rotation of v about unit axes by angles (row-wise)."""
    c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
    return v * c + cross(axis, v) * s + axis * np.einsum("ij,ij->i", axis, v)[:, None] * (1.0 - c)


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
    """
    a, b = pairs[:, 0], pairs[:, 1]
    rsum = radius[a] + radius[b]
    l0 = ref_pos[b] - ref_pos[a]
    dist0 = np.linalg.norm(l0, axis=1)
    du = u[b] - u[a]
    if small:
        branch = l0
        n = l0 / dist0[:, None]
        overlap = (rsum - dist0) - np.einsum("ij,ij->i", n, du)
        dist = rsum - overlap
    else:
        branch = l0 + du
        dist = np.linalg.norm(branch, axis=1)
        n = branch / dist[:, None]
        # |l0 + du| − |l0| without cancellation: (2 l0·du + |du|²)/(|l| + |l0|)
        growth = (2.0 * np.einsum("ij,ij->i", l0, du) + np.einsum("ij,ij->i", du, du)) / (
            dist + dist0
        )
        overlap = (rsum - dist0) - growth
    active = overlap >= -law.touch_tol * rsum
    fn = np.where(active, law.kn * np.maximum(overlap, 0.0), 0.0)

    dd = disp[b] - disp[a]
    if rotations:
        dd = dd + cross(n, theta[a]) + cross(n, theta[b])
    ddt = dd - n * np.einsum("ij,ij->i", n, dd)[:, None]
    if small:
        ft_rot = ft_old
    else:
        ft_rot = rotate_to(ft_old, n_old, n)
        if rotations:
            # twist of the contact frame about n by the mean spin of the two spheres
            spin = 0.5 * (
                np.einsum("ij,ij->i", theta[a], n) / radius[a]
                + np.einsum("ij,ij->i", theta[b], n) / radius[b]
            )
            ft_rot = rotate_about(ft_rot, n, spin)
        ft_rot = ft_rot - n * np.einsum("ij,ij->i", n, ft_rot)[:, None]
    ft_trial = np.where(active[:, None], ft_rot - law.kt * ddt, 0.0)
    trial_norm = np.linalg.norm(ft_trial, axis=1)
    limit = law.mu * fn
    sliding = active & (trial_norm > limit)
    scale = np.ones_like(trial_norm)
    nz = sliding & (trial_norm > 0)
    scale[nz] = limit[nz] / trial_norm[nz]
    ft = ft_trial * scale[:, None]
    slip = np.zeros_like(fn)
    if law.kt > 0:
        slip[sliding] = (trial_norm[sliding] - limit[sliding]) / law.kt

    # consistent tangent D (df = −D Δd): normal kn n nᵀ; sticking kt P; sliding loses the
    # tangential stiffness along the slip direction and couples ft to fn through μ.
    P = np.eye(3)[None] - n[:, :, None] * n[:, None, :]
    D = law.kn * n[:, :, None] * n[:, None, :] + law.kt * P
    if sliding.any():
        s = sliding
        that = np.zeros((s.sum(), 3))
        pos_t = trial_norm[s] > 0
        that[pos_t] = ft_trial[s][pos_t] / trial_norm[s][pos_t, None]
        ratio = np.where(
            trial_norm[s] > 0, limit[s] / np.where(trial_norm[s] > 0, trial_norm[s], 1.0), 0.0
        )
        tt = that[:, :, None] * that[:, None, :]
        Ds = (
            law.kn * n[s][:, :, None] * n[s][:, None, :]
            + law.mu * law.kn * that[:, :, None] * n[s][:, None, :]
            + law.kt * ratio[:, None, None] * (P[s] - tt)
        )
        D[s] = Ds
    # Touching but unloaded contacts (fn = 0) "slide" at any tangential trial; their
    # consistent tangent would drop kt and leave rotations without stiffness on the very
    # first iteration from the stress-free state. Use the sticking tangent there: only
    # Newton's path changes, the residual (and so the equilibrium) stays exact.
    unloaded = sliding & (fn <= 0)
    D[unloaded] = law.kn * n[unloaded][:, :, None] * n[unloaded][:, None, :] + law.kt * P[unloaded]
    D[~active] = 0.0
    geo = np.where(active & ~np.full_like(active, small), fn / dist, 0.0)
    return ContactState(
        normal=n,
        branch=branch,
        dist=dist,
        overlap=overlap,
        active=active,
        fn=fn,
        ft=ft,
        ft_trial=ft_trial,
        sliding=sliding & (fn > 0),
        slip=slip,
        D=D,
        geo=geo,
    )
