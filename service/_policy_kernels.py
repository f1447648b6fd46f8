"""Compiled node-by-node arithmetic of ``auto``'s choice (:mod:`service.policy`).

``auto`` compares P2N2's and WLS's answers over every node (their disagreement and
P2N2's weight, two medians) and, where both hold, combines them. As NumPy operations on
the 247 nodes of IEEE 123 that was some forty calls, 270 µs of an ``auto`` estimate's
~3 ms, all of it holding the GIL that the server's event loop waits for; here it is one
call of a few µs. The formulas are :func:`grid.calibration.inverse_variance`'s and the
policy's, element for element in the same order, so that the numbers are the same bits.
Compiled by Numba on first use (:func:`warm`) and cached beside this file.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _weight(sa: float, sb: float, rho: float) -> float:
    """Least-variance weight of estimate a against b (``inverse_variance``'s ``w_a``)."""
    cab = rho * sa * sb
    w = (sb * sb - cab) / (sa * sa + sb * sb - 2.0 * cab)
    if w < 0.0:  # np.clip's: a NaN stays NaN
        return 0.0
    if w > 1.0:
        return 1.0
    return w


@njit(cache=True, nogil=True)
def agreement(vm_f: np.ndarray, va_f: np.ndarray, svm_f: np.ndarray, sva_f: np.ndarray,
              vm_w: np.ndarray, va_w: np.ndarray, svm_w: np.ndarray, sva_w: np.ndarray,
              rho: float, out: np.ndarray) -> tuple[float, float, int]:
    """P2N2's (``_f``) and WLS's (``_w``) answers node by node.

    Nodes whose WLS sigmas are not finite and positive keep P2N2's answer and take no
    part in the medians.

    Args:
        vm_f: P2N2's magnitudes (p.u.).
        va_f: its angles (degrees).
        svm_f: its magnitudes' standard deviations.
        sva_f: its angles' standard deviations.
        vm_w: WLS's magnitudes.
        va_w: its angles.
        svm_w: its magnitudes' standard deviations.
        sva_w: its angles' standard deviations.
        rho: the correlation assumed between the two errors.
        out: (4, nodes), filled with the combined magnitudes, angles (degrees) and their
            standard deviations.

    Returns:
        (median disagreement of the magnitudes in combined standard deviations, 0 where
        no node has WLS sigmas; median P2N2 weight of the magnitudes, 1 where none has;
        nodes without WLS sigmas).
    """
    n = vm_f.shape[0]
    z = np.empty(n)
    share = np.empty(n)
    k = 0
    for i in range(n):
        sw, saw = svm_w[i], sva_w[i]
        if not (np.isfinite(sw) and sw > 0 and np.isfinite(saw) and saw > 0):
            out[0, i], out[1, i], out[2, i], out[3, i] = vm_f[i], va_f[i], svm_f[i], sva_f[i]
            continue
        sf = svm_f[i]
        z[k] = abs(vm_f[i] - vm_w[i]) / np.sqrt(sf * sf + sw * sw)
        w = _weight(sf, sw, rho)
        share[k] = w
        k += 1
        out[0, i] = w * vm_f[i] + (1.0 - w) * vm_w[i]
        out[2, i] = w * sf + (1.0 - w) * sw
        d_va = (va_f[i] - va_w[i] + 180.0) % 360.0 - 180.0  # P2N2's angle relative to WLS's
        wa = _weight(sva_f[i], saw, rho)
        d = wa * d_va + (1.0 - wa) * 0.0
        out[1, i] = (va_w[i] + d + 180.0) % 360.0 - 180.0
        out[3, i] = wa * sva_f[i] + (1.0 - wa) * saw
    if k == 0:
        return 0.0, 1.0, n
    return float(np.median(z[:k])), float(np.median(share[:k])), n - k


def warm() -> None:
    """Load (or compile) the kernel now rather than on the first ``auto`` answer.

    Also with P2N2's sigmas read-only, as an answer's calibrated ones are: a form no
    warm-up made was compiled by the first ``auto`` request of a fresh install (1.9 s).
    """
    one = np.ones(1)
    fixed = np.ones(1)
    fixed.setflags(write=False)
    agreement(one, one, one, one, one, one, one, one, 0.5, np.empty((4, 1)))
    agreement(one, one, fixed, fixed, one, one, one, one, 0.5, np.empty((4, 1)))
