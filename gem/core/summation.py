"""numpy's summation order in compiled code, so that a sum taken inside a compiled loop
rounds as the numpy expression it replaces (the reference runs were made with numpy)."""

from __future__ import annotations

from numba import njit


@njit(cache=True)
def pairwise_sum(a):
    """np.sum of a contiguous float64 array, summed in numpy's pairwise order (blocks of
    128, eight accumulators), so that a mean rounds as np.mean does."""
    n = a.shape[0]
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[i]
        return res
    if n <= 128:
        r = a[:8].copy()
        i = 8
        while i < n - (n % 8):
            for j in range(8):
                r[j] += a[i + j]
            i += 8
        res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
        while i < n:
            res += a[i]
            i += 1
        return res
    n2 = n // 2
    n2 -= n2 % 8
    return pairwise_sum(a[:n2]) + pairwise_sum(a[n2:])
