"""Compiled kernels of P2N2's per-request work around the inference (:mod:`service.p2n2`).

Around an onnxruntime run the caches hold the network's weights, and each NumPy call
pays for its dispatch code afresh: timed between inferences, encoding one snapshot took
29 µs as NumPy operations and 16 µs here, checking and widening its outputs 34 µs and
18 µs; ``dsse bench --only p2n2`` went from 0.36-0.43 to 0.35-0.39 ms in alternating runs.
Compiled by Numba on first use and cached beside this file; no Python object, no GIL.
"""

from __future__ import annotations

import numpy as np
from numba import njit

F32_MAX = float(np.finfo(np.float32).max)


@njit(cache=True, nogil=True)
def fill_rows(values: np.ndarray, x: np.ndarray, magnitude: np.ndarray, angle: np.ndarray,
              phasor_column: np.ndarray, imag_column: np.ndarray, raw_position: np.ndarray,
              raw_column: np.ndarray) -> None:
    """Write rows of a layout's values into the inputs ``x`` (rows preset to the base).

    Phasors (magnitude, angle in degrees) go in as their rectangular parts, other
    channels as they are (see :class:`service.p2n2._Encoding`).
    """
    for r in range(values.shape[0]):
        for k in range(magnitude.shape[0]):
            m = values[r, magnitude[k]]
            a = np.radians(values[r, angle[k]])
            x[r, phasor_column[k]] = m * np.cos(a)
            x[r, imag_column[k]] = m * np.sin(a)
        for k in range(raw_position.shape[0]):
            x[r, raw_column[k]] = values[r, raw_position[k]]


@njit(cache=True, nogil=True)
def encode_one(values: np.ndarray, base: np.ndarray, magnitude: np.ndarray,
               angle: np.ndarray, phasor_column: np.ndarray, imag_column: np.ndarray,
               raw_position: np.ndarray, raw_column: np.ndarray, hi: np.ndarray,
               lo: np.ndarray) -> tuple[np.ndarray, bool, bool]:
    """One snapshot's inputs as :func:`fill_rows` makes them, in single precision.

    Returns:
        ``(x, fits, outside)``: ``x`` (1 x inputs, float32); ``fits`` whether every input
        lies within float32's range; ``outside`` as :func:`leaves_range` (float32
        margins).
    """
    wide = np.empty((1, base.shape[0]))
    wide[0] = base
    fill_rows(values.reshape(1, -1), wide, magnitude, angle, phasor_column, imag_column,
              raw_position, raw_column)
    x = np.empty((1, base.shape[0]), dtype=np.float32)
    fits = True
    for j in range(base.shape[0]):
        v = wide[0, j]
        if not abs(v) <= F32_MAX:
            fits = False
        x[0, j] = v
    return x, fits, leaves_range(x, hi, lo)


@njit(cache=True, nogil=True)
def leaves_range(x: np.ndarray, hi: np.ndarray, lo: np.ndarray) -> bool:
    """Whether a feature of rows ``x`` (its first ``len(hi)`` columns) leaves ``[lo, hi]``."""
    for r in range(x.shape[0]):
        for j in range(hi.shape[0]):
            if x[r, j] > hi[j] or x[r, j] < lo[j]:
                return True
    return False


@njit(cache=True, nogil=True)
def decode_rows(vm: np.ndarray, va: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The network's outputs (rows x nodes) in double precision; whether each row is finite."""
    rows, n = vm.shape
    vm64 = np.empty((rows, n))
    va64 = np.empty((rows, n))
    finite = np.ones(rows, dtype=np.bool_)
    for r in range(rows):
        for i in range(n):
            a = np.float64(vm[r, i])
            b = np.float64(va[r, i])
            vm64[r, i] = a
            va64[r, i] = b
            if not (np.isfinite(a) and np.isfinite(b)):
                finite[r] = False
    return vm64, va64, finite


@njit(cache=True, nogil=True)
def sigma_ratio(values: np.ndarray, sigmas: np.ndarray, value_position: np.ndarray,
                sigma_position: np.ndarray, plan_rel_sigma: np.ndarray) -> float:
    """The median of ``sigma / |value| / plan_rel_sigma`` over the power inputs.

    Inputs with ``|value|`` at most 1e-3 are left out; 1.0 where none is left (see
    :meth:`service.registry.PlanModels.pick`).
    """
    ratios = np.empty(value_position.shape[0])
    n = 0
    for i in range(value_position.shape[0]):
        v = abs(values[value_position[i]])
        if v > 1e-3:
            ratios[n] = sigmas[sigma_position[i]] / v / plan_rel_sigma[i]
            n += 1
    if n == 0:
        return 1.0
    srt = np.sort(ratios[:n])
    return 0.5 * (srt[(n - 1) // 2] + srt[n // 2])
