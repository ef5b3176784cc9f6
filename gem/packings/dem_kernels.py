"""Compiled kernels of the generator's jamming DEM (``gem.packings.random._Dem``).

The whole-array numpy step cost 6.7 ms at 10⁴ spheres, three quarters of it in some forty
array calls over the Verlet pairs and a k-d tree rebuild of the Verlet list, so 10⁵
spheres took over an hour to jam. Here the pair loop, the scatter to the spheres, the
integration, the walls and the Verlet list (a cell list) are one compiled pass each, over
rows (n, 3) that ``_Dem`` keeps in a spatial order (neighbours near in memory: the step
was bound by cache misses at 10⁵ spheres). Every operation
rounds as the numpy code did, in the same order, so the packings are bit for bit those
the numpy DEM made (tests/test_random_large.py regenerates the committed random1k):

- each vector component as numpy computed it (``(a0*b0 + a1*b1) + a2*b2`` for a sum
  over the component axis, the cross product's two products and one difference);
- each sphere's net force summed as ``numpy.bincount`` summed it, from 0 in the order of
  the concatenated (first-sphere, second-sphere) pair list, which ``incidence`` records.

Serial on purpose: numba's parallel loops were 20 times slower here than serial ones
(the threads' wake-up at every one of the tens of thousands of steps, with the TBB layer
that mkl brings), and only 1.2 times faster with OpenMP on 2 cores.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def incidence(first, second, ident):
    """CSR of each sphere's entries in ``concatenate([first, second])``: ``(start,
    entry)``, sphere i's entries ``entry[start[i]:start[i + 1]]``, an entry below
    len(first) a pair in which i is the first sphere. In numpy.bincount's summation order
    over the pair list sorted by sphere ``ident`` (the drawn ids): the pairs in which i is
    first, by the other's ident, then those in which it is second, by the other's."""
    m = first.shape[0]
    n = ident.shape[0]
    start = np.zeros(n + 1, np.int64)
    for k in range(m):
        start[first[k] + 1] += 1
        start[second[k] + 1] += 1
    for i in range(n):
        start[i + 1] += start[i]
    fill = start[:-1].copy()
    entry = np.empty(2 * m, np.int64)
    for k in range(m):
        entry[fill[first[k]]] = k
        fill[first[k]] += 1
    n_first = fill.copy()  # where each sphere's second-side entries begin
    for k in range(m):
        entry[fill[second[k]]] = m + k
        fill[second[k]] += 1
    for i in range(n):
        _sort_by(entry, start[i], n_first[i], ident, second, 0)
        _sort_by(entry, n_first[i], start[i + 1], ident, first, m)
    return start, entry


@njit(cache=True, inline="always")
def _sort_by(entry, lo, hi, ident, other, offset):
    """Insertion sort of entry[lo:hi] by ident[other[entry - offset]] (a dozen at most)."""
    for q in range(lo + 1, hi):
        e = entry[q]
        key = ident[other[e - offset]]
        s = q - 1
        while s >= lo and ident[other[entry[s] - offset]] > key:
            entry[s + 1] = entry[s]
            s -= 1
        entry[s + 1] = e


@njit(cache=True)
def pair_forces(x, v, w, first, second, r_first, r_second, rsum, ft, kt_dt, mu, f, t, fn):
    """Per Verlet pair k: normal force ``fn[k]`` (kn = 1; 0 if open), tangential spring
    ``ft[k]`` advanced by one step of relative motion and capped by Coulomb (in place),
    force on the first sphere ``f[k]`` and the torque arm product ``t[k] = n × ft``.
    Arrays are (m, 3) / (n, 3) as in ``_Dem``."""
    for k in range(first.shape[0]):
        i, j = first[k], second[k]
        d0 = x[j, 0] - x[i, 0]
        d1 = x[j, 1] - x[i, 1]
        d2 = x[j, 2] - x[i, 2]
        dist = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        ov = rsum[k] - dist
        n0, n1, n2 = d0 / dist, d1 / dist, d2 / dist
        fnk = ov if ov > 0 else 0.0
        a0 = w[i, 0] * r_first[k] + w[j, 0] * r_second[k]
        a1 = w[i, 1] * r_first[k] + w[j, 1] * r_second[k]
        a2 = w[i, 2] * r_first[k] + w[j, 2] * r_second[k]
        s0 = ft[k, 0] + kt_dt * ((v[j, 0] - v[i, 0]) - (a1 * n2 - a2 * n1))
        s1 = ft[k, 1] + kt_dt * ((v[j, 1] - v[i, 1]) - (a2 * n0 - a0 * n2))
        s2 = ft[k, 2] + kt_dt * ((v[j, 2] - v[i, 2]) - (a0 * n1 - a1 * n0))
        dot = s0 * n0 + s1 * n1 + s2 * n2
        s0 -= dot * n0
        s1 -= dot * n1
        s2 -= dot * n2
        cap = mu * fnk
        mag = np.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
        if mag > cap:
            scale = cap / (mag if mag > 0 else 1.0)
            s0 *= scale
            s1 *= scale
            s2 *= scale
        ft[k, 0], ft[k, 1], ft[k, 2] = s0, s1, s2
        fn[k] = fnk
        f[k, 0] = s0 - fnk * n0
        f[k, 1] = s1 - fnk * n1
        f[k, 2] = s2 - fnk * n2
        t[k, 0] = n1 * s2 - n2 * s1
        t[k, 1] = n2 * s0 - n0 * s2
        t[k, 2] = n0 * s1 - n1 * s0


@njit(cache=True)
def gather(start, entry, f, t, r_first, r_second, force, torque):
    """Net contact force and torque on every sphere, (n, 3), each summed from 0 in
    ``entry`` order: +f and t·r_first where the sphere is a pair's first, -f and
    t·r_second where it is its second."""
    m = f.shape[0]
    for i in range(start.shape[0] - 1):
        f0 = f1 = f2 = t0 = t1 = t2 = 0.0
        for p in range(start[i], start[i + 1]):
            k = entry[p]
            if k < m:
                f0 += f[k, 0]
                f1 += f[k, 1]
                f2 += f[k, 2]
                t0 += t[k, 0] * r_first[k]
                t1 += t[k, 1] * r_first[k]
                t2 += t[k, 2] * r_first[k]
            else:
                k -= m
                f0 += -f[k, 0]
                f1 += -f[k, 1]
                f2 += -f[k, 2]
                t0 += t[k, 0] * r_second[k]
                t1 += t[k, 1] * r_second[k]
                t2 += t[k, 2] * r_second[k]
        force[i, 0], force[i, 1], force[i, 2] = f0, f1, f2
        torque[i, 0], torque[i, 1], torque[i, 2] = t0, t1, t2


@njit(cache=True)
def integrate(force, torque, v, w, x, inv_inertia_dt, dt, damping):
    """One step of Cundall-damped explicit integration, in place: each force and torque
    component less ``damping`` × its magnitude against the velocity, then velocities and
    positions (unit masses; ``inv_inertia_dt`` = dt / moment of inertia per sphere)."""
    for i in range(x.shape[0]):
        for a in range(3):
            fa = force[i, a] - damping * abs(force[i, a]) * np.sign(v[i, a])
            ta = torque[i, a] - damping * abs(torque[i, a]) * np.sign(w[i, a])
            v[i, a] += fa * dt
            w[i, a] += ta * inv_inertia_dt[i]
            x[i, a] += v[i, a] * dt


@njit(cache=True, inline="always")
def _partners(i, x, r, ident, skin, cell, dims, cell_start, members, out, base):
    """Number of near partners j > i of sphere i; with base >= 0 they are also written
    to out[base:] as (i, j), in increasing j."""
    ci = cell[i]
    c2 = ci % dims[2]
    c1 = (ci // dims[2]) % dims[1]
    c0 = ci // (dims[2] * dims[1])
    k = 0
    for e0 in range(max(c0 - 1, 0), min(c0 + 2, dims[0])):
        for e1 in range(max(c1 - 1, 0), min(c1 + 2, dims[1])):
            for e2 in range(max(c2 - 1, 0), min(c2 + 2, dims[2])):
                c = (e0 * dims[1] + e1) * dims[2] + e2
                for p in range(cell_start[c], cell_start[c + 1]):
                    j = members[p]
                    if j <= i:
                        continue
                    a, b = (i, j) if ident[i] < ident[j] else (j, i)
                    d0 = x[b, 0] - x[a, 0]
                    d1 = x[b, 1] - x[a, 1]
                    d2 = x[b, 2] - x[a, 2]
                    if np.sqrt(d0 * d0 + d1 * d1 + d2 * d2) - r[a] - r[b] < skin:
                        if base >= 0:
                            out[base + k, 0] = i
                            out[base + k, 1] = j
                        k += 1
    if base >= 0:  # insertion sort of i's partners (a few dozen at most)
        for q in range(base + 1, base + k):
            v = out[q, 1]
            s = q - 1
            while s >= base and out[s, 1] > v:
                out[s + 1, 1] = out[s, 1]
                s -= 1
            out[s + 1, 1] = v
    return k


@njit(cache=True)
def near_pairs(x, r, ident, reach, skin):
    """All pairs (i, j), i < j, with ``(|x_j - x_i| - r_i) - r_j < skin``, (m, 2) in
    lexicographic order: the Verlet list, by a cell list of cell size ``reach`` (at least
    the largest r_i + r_j + skin). The gap is computed from the sphere of smaller
    ``ident`` (drawn id) to the other and rounds as numpy.linalg.norm's does, so the list
    is the one the k-d tree and numpy filter gave in drawn order."""
    n = x.shape[0]
    lo = np.empty(3)
    dims = np.empty(3, np.int64)
    for a in range(3):
        lo[a] = x[:, a].min()
        dims[a] = max(1, int((x[:, a].max() - lo[a]) / reach) + 1)
    cell = np.empty(n, np.int64)
    for i in range(n):
        c = 0
        for a in range(3):
            c = c * dims[a] + min(int((x[i, a] - lo[a]) / reach), dims[a] - 1)
        cell[i] = c
    n_cells = dims[0] * dims[1] * dims[2]
    cell_start = np.zeros(n_cells + 1, np.int64)
    for i in range(n):
        cell_start[cell[i] + 1] += 1
    for c in range(n_cells):
        cell_start[c + 1] += cell_start[c]
    fill = cell_start[:-1].copy()
    members = np.empty(n, np.int64)
    for i in range(n):  # by id within a cell
        members[fill[cell[i]]] = i
        fill[cell[i]] += 1
    count = np.zeros(n + 1, np.int64)
    nothing = np.empty((0, 2), np.int64)
    for i in range(n):  # first pass counts, second writes
        count[i + 1] = _partners(i, x, r, ident, skin, cell, dims, cell_start, members, nothing, -1)
    for i in range(n):
        count[i + 1] += count[i]
    out = np.empty((count[n], 2), np.int64)
    for i in range(n):
        _partners(i, x, r, ident, skin, cell, dims, cell_start, members, out, count[i])
    return out


@njit(cache=True)
def carry_springs(old_keys, old_ft, new_keys):
    """Tangential springs of the pairs in ``new_keys`` that were in ``old_keys`` (both
    sorted ascending), zero for the new ones: (len(new_keys), 3)."""
    ft = np.zeros((new_keys.shape[0], 3))
    p = 0
    for k in range(new_keys.shape[0]):
        while p < old_keys.shape[0] and old_keys[p] < new_keys[k]:
            p += 1
        if p < old_keys.shape[0] and old_keys[p] == new_keys[k]:
            for a in range(3):
                ft[k, a] = old_ft[p, a]
    return ft


@njit(cache=True)
def wall_overlaps(x, r, h, ident, force):
    """Overlaps with the frictionless walls at -h (``lo``) and +h (``hi``) of every sphere
    and axis, (3, n) with sphere i in column ident[i] (drawn order, whose sums are the
    numpy DEM's); adds lo - hi to ``force`` (n, 3) in place."""
    n = x.shape[0]
    lo = np.empty((3, n))
    hi = np.empty((3, n))
    for i in range(n):
        for a in range(3):
            under = max(r[i] - (x[i, a] + h), 0.0)
            over = max(r[i] - (h - x[i, a]), 0.0)
            lo[a, ident[i]] = under
            hi[a, ident[i]] = over
            force[i, a] += under - over
    return lo, hi
