"""The localisation's two inner fits, compiled (client/localise.py calls them).

Localising one episode runs thousands of small EM and Newton loops (at most 7 amplitudes, a
few hundred ticks); numpy spent most of their time calling into itself between iterations
(about 20 us a step), so they are compiled by numba: the same updates in the same order, equal
to the numpy form within 1e-12 relative (tests/test_localise.py). A module of its own so that
what reads only localise's Scan does not import numba.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def em(counts, F, theta, cap, iterations):  # pragma: no cover (compiled)
    """Run `iterations` EM updates of theta [C, J] in place for F [C, J, T] (fit_amplitudes)."""
    C, J, T = F.shape
    denom, back = np.empty(J), np.empty(J)
    for c in range(C):
        for j in range(J):
            s = 0.0
            for t in range(T):
                s += F[c, j, t]
            denom[j] = max(s, 1e-30)
        for _ in range(iterations):
            back[:] = 0.0
            for t in range(T):  # lam_t, then its share of every amplitude's update
                s = 0.0
                for j in range(J):
                    s += theta[c, j] * F[c, j, t]
                q = counts[t] / max(s, 1e-12)
                for j in range(J):
                    back[j] += F[c, j, t] * q
            for j in range(J):
                theta[c, j] = min(theta[c, j] * back[j] / denom[j], cap[j])


@numba.njit(cache=True)
def newton(counts, lam0, F, a, iterations):  # pragma: no cover (compiled)
    """Fill a [C] with _profile_amplitudes' Newton iterations for F [C, T]."""
    C, T = F.shape
    for c in range(C):
        num, den = 0.0, 0.0
        for t in range(T):
            num += max(counts[t] - lam0[t], 0.0) * F[c, t]
            den += F[c, t] ** 2
        x = max(num / max(den, 1e-30), 0.0)
        for _ in range(iterations):
            g, f, h = 0.0, 0.0, 0.0
            for t in range(T):
                lam = lam0[t] + x * F[c, t]
                g += counts[t] * F[c, t] / lam
                f += F[c, t]
                h -= counts[t] * F[c, t] ** 2 / lam**2
            x = max(x - (g - f) / min(h, -1e-30), 0.0)
        a[c] = x
