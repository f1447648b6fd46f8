"""``auto``'s compiled node-by-node arithmetic against the formulas in NumPy: same bits."""

from __future__ import annotations

import numpy as np
import pytest

from grid.calibration import inverse_variance
from service import _policy_kernels
from service.policy import ERROR_CORRELATION


def _numpy(vm_f: np.ndarray, va_f: np.ndarray, svm_f: np.ndarray, sva_f: np.ndarray,
           vm_w: np.ndarray, va_w: np.ndarray, svm_w: np.ndarray, sva_w: np.ndarray,
           rho: float) -> tuple[float, float, int, np.ndarray]:
    """The choice's figures as NumPy operations over arrays."""
    ok = np.isfinite(svm_w) & (svm_w > 0) & np.isfinite(sva_w) & (sva_w > 0)
    if ok.any():
        z = float(np.median(np.abs(vm_f[ok] - vm_w[ok])
                            / np.sqrt(np.square(svm_f[ok]) + np.square(svm_w[ok]))))
        sf, sw = svm_f[ok], svm_w[ok]
        c = rho * sf * sw
        share = float(np.median(np.clip((sw ** 2 - c) / (sf ** 2 + sw ** 2 - 2 * c), 0.0, 1.0)))
    else:
        z, share = 0.0, 1.0
    vm, sv = inverse_variance(vm_f, svm_f, vm_w, np.where(ok, svm_w, 1.0), rho)
    d_va = (va_f - va_w + 180.0) % 360.0 - 180.0
    d, sa = inverse_variance(d_va, sva_f, np.zeros_like(va_w), np.where(ok, sva_w, 1.0), rho)
    va = (va_w + d + 180.0) % 360.0 - 180.0
    vm, sv = np.where(ok, vm, vm_f), np.where(ok, sv, svm_f)
    va, sa = np.where(ok, va, va_f), np.where(ok, sa, sva_f)
    return z, share, int((~ok).sum()), np.stack([vm, va, sv, sa])


@pytest.mark.parametrize(("nodes", "missing_every", "seed"), [
    (247, 0, 0),  # every node has WLS sigmas, an odd count
    (246, 0, 1),  # an even count: the medians average two middle values
    (247, 3, 2),  # a third of the nodes without (zero, NaN or infinite WLS sigmas)
    (12, 1, 3),   # none with: P2N2's answer, medians 0 and 1
    (1, 0, 4),
])
def test_the_kernel_gives_the_numpy_formulas_bits(nodes: int, missing_every: int,
                                                  seed: int) -> None:
    rng = np.random.default_rng(seed)
    vm_f = 1.0 + 0.02 * rng.standard_normal(nodes)
    vm_w = vm_f + 1e-3 * rng.standard_normal(nodes)
    va_f = rng.uniform(-180.0, 180.0, nodes)  # angles near ±180 wrap in the combination
    va_w = (va_f + 0.5 * rng.standard_normal(nodes) + 180.0) % 360.0 - 180.0
    svm_f, sva_f = rng.uniform(1e-4, 5e-3, nodes), rng.uniform(1e-3, 0.5, nodes)
    svm_w, sva_w = rng.uniform(1e-4, 5e-3, nodes), rng.uniform(1e-3, 0.5, nodes)
    if missing_every:
        holes = np.arange(nodes) % missing_every == 0
        svm_w[holes] = rng.choice([0.0, np.nan, np.inf], int(holes.sum()))
        sva_w[holes[::-1]] = 0.0
    args = (vm_f, va_f, svm_f, sva_f, vm_w, va_w, svm_w, sva_w)
    out = np.empty((4, nodes))
    z, share, missing = _policy_kernels.agreement(*args, ERROR_CORRELATION, out)
    z_np, share_np, missing_np, out_np = _numpy(*args, ERROR_CORRELATION)
    assert (z, share, missing) == (z_np, share_np, missing_np)
    np.testing.assert_array_equal(out, out_np)
    if missing_every == 1:
        assert (z, share, missing) == (0.0, 1.0, nodes)
        np.testing.assert_array_equal(out, np.stack([vm_f, va_f, svm_f, sva_f]))
