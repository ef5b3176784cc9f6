"""Equilibrium of one stress-controlled stage by Newton–Raphson (paper eq. 9).

From the last equilibrium, find the free DOFs and the three boundary strains such that
every free DOF is balanced and σ_kk = target_k. Within a stage the tangential forces are
updated from the *total* stage increment (elastic predictor, Coulomb corrector), so the
result does not depend on the iteration history, and the tangent is the consistent one.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from gem.solver import assembly, kinematics


@dataclass
class Equilibrium:
    """A converged state: positions, boundary strain and the contact history."""

    pos: np.ndarray            # (N,3) current centres (about the boundary centre)
    u: np.ndarray              # (N,3) displacement from the reference: kept apart from pos so
                               # that overlaps never come from differences of nearly equal
                               # distances (precision eps·|du|, not eps·d)
    strain: np.ndarray         # (3,)
    pairs: np.ndarray          # (m,2) candidate pairs (i<j)
    ft: np.ndarray             # (m,3) tangential force on id2 by id1
    normal: np.ndarray         # (m,3)
    dissipation: float = 0.0   # cumulative frictional work
    work: float = 0.0          # cumulative work done on the boundary
    Q: np.ndarray = field(default_factory=lambda: np.zeros(3))  # boundary virial at this state
    contacts: kinematics.ContactState | None = None


@dataclass
class Problem:
    """Everything about a scene the stage solver needs, fixed for the whole path."""

    radius: np.ndarray
    boundary: np.ndarray
    ref_pos: np.ndarray
    centre: np.ndarray
    volume0: float
    law: kinematics.ContactLaw
    dofs: assembly.DofMap
    small: bool
    tolerance: float
    max_iterations: int
    max_strain_increment: float
    p_scale: float                   # stress scale of the residual (p0)
    jump_factor: float = 10.0        # converged strain off the tangent prediction by more: a snap
    candidate_margin: float = 0.1    # candidate pairs: gap < margin·(r1+r2)
    regularised_solves: int = 0      # linear solves that needed a diagonal shift (reported)


@dataclass
class StageResult:
    converged: bool
    iterations: int
    residual: float
    reason: str = ""
    equilibrium: Equilibrium | None = None
    jump_ratio: float = 0.0   # |converged − predicted strain increment| / |predicted|


def candidate_pairs(pos, radius, margin):
    from gem.packing import contact_pairs

    pairs, _ = contact_pairs(pos, radius, margin)
    return pairs


def carry_history(old: Equilibrium, pairs: np.ndarray, n: int):
    """Tangential force and normal of the new candidate list, from the old one by pair key."""
    ft = np.zeros((len(pairs), 3))
    l = old.pos[pairs[:, 1]] - old.pos[pairs[:, 0]]
    normal = l / np.linalg.norm(l, axis=1)[:, None]
    if len(old.pairs):
        old_key = old.pairs[:, 0] * n + old.pairs[:, 1]
        new_key = pairs[:, 0] * n + pairs[:, 1]
        order = np.argsort(old_key)
        loc = np.searchsorted(old_key[order], new_key)
        loc = np.minimum(loc, len(old_key) - 1)
        hit = old_key[order][loc] == new_key
        ft[hit] = old.ft[order][loc[hit]]
        normal[hit] = old.normal[order][loc[hit]]
    return ft, normal


def _weights(prob: Problem, strain):
    """W_k with σ_kk = Q_k / W_k, and dW_k/dε_j."""
    if prob.small:
        return np.full(3, prob.volume0), np.zeros((3, 3))
    one = 1.0 - strain
    W = prob.volume0 * np.array([one[1] * one[2], one[0] * one[2], one[0] * one[1]])
    dW = np.zeros((3, 3))
    for k in range(3):
        for j in range(3):
            if j != k:
                other = [i for i in range(3) if i not in (k, j)][0]
                dW[k, j] = -prob.volume0 * one[other]
    return W, dW


class _Trial:
    """Evaluate the residual and state for one vector of unknowns z."""

    def __init__(self, prob: Problem, eq: Equilibrium, pairs, ft_old, n_old):
        self.prob, self.eq, self.pairs, self.ft_old, self.n_old = prob, eq, pairs, ft_old, n_old
        self.n = len(prob.radius)
        self.bidx = np.flatnonzero(prob.boundary)
        self.arm = (prob.ref_pos[self.bidx] - prob.centre)  # (nb,3) (X_b − c)

    def __call__(self, z):
        prob, eq, n = self.prob, self.eq, self.n
        nf = prob.dofs.n_free
        q = np.zeros(6 * n)
        q[prob.dofs.free] = z[:nf]
        q = q.reshape(n, 6)
        strain = z[nf:]
        disp = q[:, :3].copy()
        theta = q[:, 3:].copy()
        # boundary: u_b = −E (X_b − c) exactly (SPEC §2), its increment likewise
        disp[self.bidx] = -(strain - eq.strain) * self.arm
        u = eq.u + disp
        u[self.bidx] = -strain * self.arm
        pos = prob.ref_pos + u
        st = kinematics.evaluate(prob.law, self.pairs, prob.radius, prob.ref_pos, u, disp, theta, self.ft_old,
                                 self.n_old, small=prob.small, rotations=prob.dofs.rotations)
        F = assembly.generalised_forces(self.pairs, st, n, prob.dofs.rotations)
        R = F[prob.dofs.free]
        Fb = F.reshape(n, 6)[self.bidx, :3]
        Q = np.einsum("bk,bk->k", Fb, self.arm)
        return pos, u, strain, st, F, R, Q


def _residuals(prob: Problem, st, R, Q, strain, target):
    """Stress-control residual G (force×length units) and the two relative residuals:
    force/moment imbalance over the mean contact force, stress error over p0."""
    W, _ = _weights(prob, strain)
    G = Q - target * W
    loaded = st.fn > 0
    fscale = np.mean(np.linalg.norm(st.force[loaded], axis=1)) if loaded.any() else prob.law.kn * prob.radius.min() * 1e-12
    force_res = np.max(np.abs(R)) / fscale if len(R) else 0.0
    stress_res = np.max(np.abs(Q / W - target)) / prob.p_scale
    return G, force_res, stress_res


def _evaluate(prob: Problem, trial, z, target):
    pos, u, strain, st, F, R, Q = trial(z)
    G, force_res, stress_res = _residuals(prob, st, R, Q, strain, target)
    return pos, u, strain, st, F, R, Q, G, max(force_res, stress_res)


def jacobian(prob: Problem, pairs, st, strain, target) -> sp.csc_matrix:
    """d[R; G]/dz: −Tᵀ K T on the free rows; Tᵀ K T − target·dW/dε on the stress rows."""
    nf = prob.dofs.n_free
    n = len(prob.radius)
    K = assembly.stiffness(pairs, st, n, prob.dofs.rotations)
    T = prob.dofs.T
    A = (T.T @ K @ T).tocsr()
    _, dW = _weights(prob, strain)
    dWz = np.zeros((3, nf + 3))
    dWz[:, nf:] = target[:, None] * dW
    return sp.vstack([-A[:nf], A[nf:] - sp.csr_matrix(dWz)]).tocsc()


def solve_stage(prob: Problem, eq: Equilibrium, target: np.ndarray, *, deadline: float | None = None) -> StageResult:
    """Newton–Raphson from ``eq`` to the equilibrium with normal stresses ``target``."""
    n = len(prob.radius)
    pairs = candidate_pairs(eq.pos, prob.radius, prob.candidate_margin)
    for _attempt in range(3):  # redo once or twice if a new contact closed outside the candidates
        ft_old, n_old = carry_history(eq, pairs, n)
        trial = _Trial(prob, eq, pairs, ft_old, n_old)
        nf = prob.dofs.n_free
        z = np.zeros(nf + 3)
        z[nf:] = eq.strain
        r_min = prob.radius.min()
        residual = np.inf
        predicted = np.zeros(3)
        it = 0
        converged = False
        reason = ""
        evaluated = None
        while True:
            if evaluated is None:
                evaluated = _evaluate(prob, trial, z, target)
            pos, u, strain, st, F, R, Q, G, residual = evaluated
            if not np.isfinite(residual):
                reason = "non-finite residual"
                break
            if residual <= prob.tolerance:
                converged = True
                break
            if np.max(np.abs(strain - eq.strain)) > prob.max_strain_increment:
                reason = f"strain jump above {prob.max_strain_increment:g}"
                break
            if it >= prob.max_iterations:
                reason = f"no convergence in {prob.max_iterations} iterations (residual {residual:.2e})"
                break
            if deadline is not None and time.monotonic() > deadline:
                reason = "wall-clock limit"
                break
            J = jacobian(prob, pairs, st, strain, target)
            rhs = -np.concatenate([R, G])
            dz = _solve(J, rhs, prob)
            if dz is None or not np.all(np.isfinite(dz)):
                reason = "singular stiffness"
                break
            # keep one iteration from throwing a sphere across the cell
            step = np.max(np.abs(dz[:nf])) if nf else 0.0
            if step > 0.25 * r_min:
                dz *= 0.25 * r_min / step
            if it == 0:
                predicted = dz[nf:].copy()  # the tangent's answer from the last equilibrium
            # Backtracking: contacts opening and slips starting make the residual
            # non-smooth; a full step can overshoot into another stick/slip state and
            # cycle there. Halve the step until the residual decreases (a few times).
            alpha = 1.0
            for _ in range(6):
                evaluated = _evaluate(prob, trial, z + alpha * dz, target)
                if evaluated[-1] < residual:
                    break
                alpha *= 0.5
            z = z + alpha * dz
            it += 1
        if not converged:
            return StageResult(False, it, float(residual) if np.isfinite(residual) else 1e300, reason)
        jump = np.max(np.abs(strain - eq.strain - predicted))
        # scale: the tangent's prediction, floored by the secant estimate (relative stress
        # step × current strain) so that a step the tangent predicts as ~0 is not a "snap"
        W0, _ = _weights(prob, eq.strain)
        secant = np.max(np.abs(target - eq.Q / W0)) / prob.p_scale * np.max(np.abs(eq.strain))
        jump_ratio = jump / max(np.max(np.abs(predicted)), secant, 1e-300)
        if jump_ratio > prob.jump_factor:
            # the equilibrium found is not the continuation of the last one: a snap-through
            # (past a limit point under stress control), i.e. no quasi-static path to it
            return StageResult(False, it, float(residual),
                               f"equilibrium jump: strain off the tangent prediction by {jump:.3g} ({jump_ratio:.3g}x)", jump_ratio=jump_ratio)
        # contacts closing between spheres that were not candidates: extend and redo
        fresh = candidate_pairs(pos, prob.radius, 0.0 if prob.small else prob.law.touch_tol)
        known = set(map(tuple, pairs.tolist()))
        missing = [p for p in map(tuple, fresh.tolist()) if p not in known]
        if prob.small or not missing:
            break
        pairs = np.unique(np.vstack([pairs, np.array(missing)]), axis=0)
    work = eq.work + float(np.sum(0.5 * (eq.Q + Q) * (strain - eq.strain)))
    # plastic work of the Coulomb corrector: |ft| times the slip it removed
    diss = eq.dissipation + float(np.sum(prob.law.mu * st.fn * st.slip))
    new = Equilibrium(pos=pos, u=u, strain=strain.copy(), pairs=pairs, ft=st.ft.copy(), normal=st.normal.copy(),
                      dissipation=diss, work=work, Q=Q.copy(), contacts=st)
    return StageResult(True, it, float(residual), "", new, jump_ratio=float(jump_ratio))


ITERATIVE_ABOVE = 20000  # unknowns; below, SuperLU is fastest (reports/bench/solver_experiment.csv)


def _block_jacobi_bicgstab(J, rhs, prob: Problem):
    """BiCGSTAB preconditioned by each sphere's own diagonal block (and the 3×3 block of
    the boundary strains). SuperLU's fill grows as N^2.4 on these 3-D contact networks
    (48 s for 47k unknowns); this converges in a few hundred cheap iterations (3 s).
    Returns None when it does not converge, and the caller factorises instead."""
    nf = prob.dofs.n_free
    group = np.r_[prob.dofs.free // 6, np.full(3, -1)]
    C = J.tocoo()
    keep = group[C.row] == group[C.col]
    P = sp.csc_matrix((C.data[keep], (C.row[keep], C.col[keep])), shape=J.shape)
    try:
        blocks = spla.splu(P)  # block diagonal: no fill
    except RuntimeError:
        return None
    M = spla.LinearOperator(J.shape, blocks.solve)
    x, info = spla.bicgstab(J, rhs, M=M, rtol=1e-12, atol=0.0, maxiter=5000)
    return x if info == 0 and np.all(np.isfinite(x)) else None


def _solve(J, rhs, prob: Problem):
    if J.shape[0] > ITERATIVE_ABOVE:
        x = _block_jacobi_bicgstab(J, rhs, prob)
        if x is not None:
            return x
    try:
        return spla.splu(J).solve(rhs)
    except RuntimeError:
        # A zero-energy mode (e.g. a sphere spinning about the line of two opposite
        # contacts): shift the diagonal slightly. Only the Newton path changes; the
        # equilibrium is still judged on the unshifted residual.
        prob.regularised_solves += 1
        shift = 1e-10 * max(abs(J.diagonal()).max(), 1.0)
        try:
            return spla.splu((J + shift * sp.eye(J.shape[0], format="csc")).tocsc()).solve(rhs)
        except RuntimeError:
            return None
