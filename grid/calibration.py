"""How far a network's answer can be trusted: calibrated sigmas and the training range.

Everything here is numpy, used at training time (to fit) and at serving time (to apply),
so that the service needs no torch.

**Per-node sigmas (split conformal).** On held-out validation snapshots the absolute
residual ``|v̂ - v|`` of every node is taken; the node's conformal quantile ``q_i`` at
coverage ``1 - alpha`` (the ``ceil((n + 1)(1 - alpha)) / n`` empirical quantile, the
finite-sample guarantee of split conformal prediction) becomes its standard deviation
``sigma_i = q_i / z`` with ``z = Φ⁻¹(1 - alpha / 2)`` (1.645 for 90 %). So ``v̂ ± 1.645 σ``
holds the truth in 90 % of exchangeable snapshots, node by node and pooled, whatever the
residuals' distribution. The same is done for the angles.

**Missing inputs.** A snapshot that lacks some of the model's inputs is estimated from
their training means, and is less accurate. ``missing_scale[k]`` is the factor by which
the sigmas of a snapshot with ``k`` imputed load meters grow, fitted the same way (pooled
conformal quantile of ``|r| / σ`` on validation snapshots with exactly ``k`` meters
dropped); beyond the fitted counts it is extrapolated linearly.

**Training range (the out-of-range guard).** Every input feature keeps its ``min`` and
``max`` over the (noisy) training snapshots and its training standard deviation ``std``.
A value further than :data:`RANGE_MARGIN_STD` standard deviations beyond the range is
*out of range*: the network is extrapolating. Its ``excess_sigmas`` is how many training
standard deviations the value lies beyond the range; the answer's sigmas are then widened
by the factor ``1 + max excess_sigmas`` and, where a voltage input (in p.u.) is out,
by that excess in p.u. added in quadrature to the magnitudes' sigmas (every node's voltage
level moves with a PMU's magnitude).

**Discrete states** (tap positions, capacitor and switch states) are exact, not noisy: a
state outside the training range is out of range whatever the margin (``margin`` 0), so a
switch state, and with it a network configuration, the model never saw always warns
(``"state": true`` in the warning); ``auto`` then lets WLS, which takes the admittance
of the reported state, carry the answer.

**Combining two estimates.** :func:`inverse_variance` combines two estimates of the same
quantity node by node, with the least-variance weights for errors of a given correlation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

COVERAGE = 0.9
Z_90 = 1.6448536269514722  # Φ⁻¹(0.95)
RANGE_MARGIN_STD = 3.0
"""An input is out of range when it lies more than this many training standard deviations
beyond its training minimum or maximum. The range of ~30,000 noisy snapshots already spans
about ±4 standard deviations of the measurement noise; heavy-tailed pseudo loads still
leave it by 1-2.3 standard deviations in 3 of 3,504 held-out lab snapshots, none by 3.
A PMU magnitude of 1.03 p.u. where training saw 1.0 ± 0.33 % noise is 5 out."""
VOLTAGE_FEATURES = frozenset({"v_re_pu", "v_im_pu", "vm_pu"})
STATE_KINDS = frozenset({"tap_position", "capacitor_state", "switch_state"})
"""Input kinds that are discrete states (exact): out of range as soon as they leave it."""
CALIBRATION_FORMAT = "dsse-calibration/1"


def conformal_quantile(abs_residuals: np.ndarray, coverage: float = COVERAGE,
                       axis: int | None = 0) -> np.ndarray:
    """The split-conformal quantile of absolute residuals along ``axis``.

    The ``ceil((n + 1) coverage)``-th smallest of ``n`` values (the largest when that
    exceeds ``n``).

    Args:
        abs_residuals: absolute residuals, calibration snapshots along ``axis``.
        coverage: the target coverage ``1 - alpha``.
        axis: the axis of the snapshots (None: all values pooled).
    """
    a = np.asarray(abs_residuals, dtype=float)
    if axis is None:
        a = a.ravel()
        axis = 0
    n = a.shape[axis]
    if n == 0:
        raise ValueError("no calibration residuals")
    k = min(n, math.ceil((n + 1) * coverage)) - 1
    return np.partition(a, k, axis=axis).take(k, axis=axis)


def conformal_sigma(residuals: np.ndarray, coverage: float = COVERAGE) -> np.ndarray:
    """Per-column sigma whose ``±z σ`` band holds ``coverage`` of the rows' residuals.

    Args:
        residuals: (snapshots, nodes) signed residuals (estimate minus truth).
        coverage: the target coverage.
    """
    z = _z(coverage)
    return np.asarray(conformal_quantile(np.abs(residuals), coverage, axis=0)) / z


def pooled_scale(residuals: np.ndarray, sigma: np.ndarray, coverage: float = COVERAGE,
                 ) -> float:
    """The factor ``s`` such that ``|r| <= z s σ`` holds for ``coverage`` of all values."""
    ratio = np.abs(residuals) / (_z(coverage) * np.maximum(sigma, 1e-300))
    return float(conformal_quantile(ratio, coverage, axis=None))


def coverage_share(residuals: np.ndarray, sigma: np.ndarray, z: float = Z_90,
                   ) -> tuple[float, np.ndarray]:
    """(pooled share, per-column share) of residuals within ``±z σ``."""
    inside = np.abs(residuals) <= z * np.asarray(sigma)
    return float(inside.mean()), inside.mean(axis=0)


def _z(coverage: float) -> float:
    from statistics import NormalDist

    return Z_90 if coverage == COVERAGE else NormalDist().inv_cdf(0.5 + coverage / 2)


def inverse_variance(a: np.ndarray, sa: np.ndarray, b: np.ndarray, sb: np.ndarray,
                     rho: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Two estimates of the same quantities combined element by element.

    The weights are those of least variance for errors of correlation ``rho``:
    ``w_a = (σ_b² - ρ σ_a σ_b) / (σ_a² + σ_b² - 2 ρ σ_a σ_b)``, clipped to 0..1 (with
    ``rho`` 0, the inverse variances). Where the two errors are correlated, the less
    precise estimate adds nothing once ``σ_a / σ_b <= ρ``: it then gets no weight. The
    combined standard deviation is the bound for fully correlated errors,
    ``w_a σ_a + w_b σ_b`` (the two estimators read the same measurements, so their errors
    are not independent): never below either's share.

    Returns:
        (combined estimate, its standard deviation).
    """
    va, vb, cab = np.square(sa), np.square(sb), rho * np.asarray(sa) * np.asarray(sb)
    wa = np.clip((vb - cab) / (va + vb - 2.0 * cab), 0.0, 1.0)
    wb = 1.0 - wa
    return wa * a + wb * b, wa * sa + wb * sb


@dataclass(frozen=True)
class Calibration:
    """A model's calibration as the manifest stores it (see the module docstring).

    Attributes:
        sigma_vm_pu: per node, the magnitude sigma of a complete snapshot.
        sigma_va_deg: per node, the angle sigma (degrees).
        missing_scale_vm: factor of the magnitude sigmas by imputed load meters (index 0..K).
        missing_scale_va: the same for the angles.
        coverage: the calibrated coverage of ``±z σ``.
        rows: residuals per node used (validation snapshots times noise draws).
        lo, hi, std: per input feature, the training range and standard deviation.
        voltage: per input feature, whether it is a voltage in p.u.
        state: per input feature, whether it is a discrete state (:data:`STATE_KINDS`).
        margin_std: the guard's margin (training standard deviations beyond the range).
        info: the rest of the manifest's calibration document.
    """

    sigma_vm_pu: np.ndarray
    sigma_va_deg: np.ndarray
    missing_scale_vm: np.ndarray
    missing_scale_va: np.ndarray
    coverage: float = COVERAGE
    rows: int = 0
    lo: np.ndarray | None = None
    hi: np.ndarray | None = None
    std: np.ndarray | None = None
    voltage: np.ndarray | None = None
    state: np.ndarray | None = None
    margin_std: float = RANGE_MARGIN_STD
    info: dict[str, Any] = field(default_factory=dict)

    def scale_for_missing(self, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sigma factors (magnitude, angle) for each snapshot's count of imputed meters."""
        return (_extrapolate(self.missing_scale_vm, counts),
                _extrapolate(self.missing_scale_va, counts))

    def excess(self, x_features: np.ndarray) -> np.ndarray:
        """(snapshots, features) training standard deviations beyond the range (0 inside)."""
        if self.lo is None or self.hi is None or self.std is None:
            return np.zeros_like(x_features)
        over = np.maximum(x_features - self.hi, self.lo - x_features)
        return np.maximum(over, 0.0) / self.std

    def margins(self) -> np.ndarray:
        """Per input feature, the guard's margin in training standard deviations.

        Raises:
            ValueError: the calibration has no training range.
        """
        if self.std is None:
            raise ValueError("the calibration has no training range")
        m = np.full(self.std.shape, self.margin_std)
        if self.state is not None:
            m[self.state] = 0.0
        return m

    def outside(self, x_features: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(excess in training standard deviations, out of range) per snapshot and feature."""
        excess = self.excess(x_features)
        if self.lo is None:
            return excess, np.zeros(excess.shape, dtype=bool)
        return excess, excess > self.margins()[None, :]

    def to_json(self) -> dict[str, Any]:
        """The manifest's ``calibration`` document (ranges live in the inputs)."""
        return {
            **self.info,
            "format": CALIBRATION_FORMAT,
            "method": "split conformal (per node), "
                      + str(self.info.get("source", "validation snapshots")),
            "coverage": self.coverage,
            "z": _z(self.coverage),
            "rows": self.rows,
            "sigma_vm_pu": [float(s) for s in self.sigma_vm_pu],
            "sigma_va_deg": [float(s) for s in self.sigma_va_deg],
            "missing_scale_vm": [float(s) for s in self.missing_scale_vm],
            "missing_scale_va": [float(s) for s in self.missing_scale_va],
            "range_margin_std": self.margin_std,
        }

    @classmethod
    def from_manifest(cls, manifest: dict[str, Any], n_nodes: int,
                      feature_names: Sequence[str] | None = None) -> Calibration | None:
        """The calibration of a manifest, None where it has none.

        Args:
            manifest: the manifest document.
            n_nodes: the feeder's node count (the sigmas' length is checked).
            feature_names: the input features in column order (with ``inputs[*].min``
                and ``max`` the ranges are read; without, no guard).

        Raises:
            ValueError: a calibration of the wrong shape or with non-positive sigmas.
        """
        doc = manifest.get("calibration")
        if not isinstance(doc, dict):
            return None
        sv = np.asarray(doc.get("sigma_vm_pu", []), dtype=float)
        sa = np.asarray(doc.get("sigma_va_deg", []), dtype=float)
        if sv.shape != (n_nodes,) or sa.shape != (n_nodes,):
            raise ValueError(f"calibration sigmas must have {n_nodes} values each")
        if not (np.isfinite(sv).all() and np.isfinite(sa).all() and (sv > 0).all()
                and (sa > 0).all()):
            raise ValueError("calibration sigmas must be finite and positive")
        mv = np.asarray(doc.get("missing_scale_vm", [1.0]), dtype=float)
        ma = np.asarray(doc.get("missing_scale_va", [1.0]), dtype=float)
        lo = hi = std = volt = state = None
        inputs = manifest.get("inputs") or []
        if inputs and all(isinstance(i, dict) and "min" in i and "max" in i for i in inputs):
            lo = np.concatenate([np.asarray(i["min"], dtype=float) for i in inputs])
            hi = np.concatenate([np.asarray(i["max"], dtype=float) for i in inputs])
            std = np.concatenate([np.asarray(i.get("std", [1.0] * len(i["min"])), dtype=float)
                                  for i in inputs])
            std = np.maximum(std, 1e-12)
            names = [f for i in inputs for f in i.get("features", [])]
            if feature_names is not None:
                names = list(feature_names)
            if len(names) != lo.size:
                raise ValueError("the inputs' ranges do not match their features")
            volt = np.asarray([n in VOLTAGE_FEATURES for n in names])
            state = np.concatenate([np.full(len(i["min"]), i.get("type") in STATE_KINDS)
                                    for i in inputs]).astype(bool)
        info = {k: v for k, v in doc.items() if k not in (
            "sigma_vm_pu", "sigma_va_deg", "missing_scale_vm", "missing_scale_va")}
        return cls(sigma_vm_pu=sv, sigma_va_deg=sa, missing_scale_vm=mv, missing_scale_va=ma,
                   coverage=float(doc.get("coverage", COVERAGE)), rows=int(doc.get("rows", 0)),
                   lo=lo, hi=hi, std=std, voltage=volt, state=state,
                   margin_std=float(doc.get("range_margin_std", RANGE_MARGIN_STD)), info=info)


def _extrapolate(scale: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """``scale[k]`` for each count, linear beyond the last (never below it)."""
    k = np.asarray(counts, dtype=float)
    last = len(scale) - 1
    inside = np.interp(np.minimum(k, last), np.arange(len(scale)), scale)
    if last < 1:
        return inside
    slope = max(float(scale[-1] - scale[-2]), 0.0)
    return inside + slope * np.maximum(k - last, 0.0)


def fit_calibration(vm_res: np.ndarray, va_res: np.ndarray,
                    missing: Sequence[tuple[int, np.ndarray, np.ndarray]] = (),
                    coverage: float = COVERAGE) -> Calibration:
    """The sigmas of complete snapshots and the factors for missing meters.

    Args:
        vm_res: (snapshots, nodes) magnitude residuals of complete validation snapshots.
        va_res: the same for the angles (degrees, wrapped).
        missing: (k, magnitude residuals, angle residuals) of snapshots lacking exactly
            ``k`` load meters, for k = 1, 2, ...
        coverage: the target coverage.
    """
    tiny_vm, tiny_va = 1e-12, 1e-10  # a node held by the source: never a zero sigma
    sv = np.maximum(conformal_sigma(vm_res, coverage), tiny_vm)
    sa = np.maximum(conformal_sigma(va_res, coverage), tiny_va)
    mv, ma = [1.0], [1.0]
    for k, (count, r_vm, r_va) in enumerate(sorted(missing, key=lambda m: m[0]), start=1):
        if count != k:
            raise ValueError("missing-meter residuals must be given for k = 1, 2, ... in turn")
        # never below the complete snapshot's (or the fewer missing) factor
        mv.append(max(pooled_scale(r_vm, sv, coverage), mv[-1]))
        ma.append(max(pooled_scale(r_va, sa, coverage), ma[-1]))
    return Calibration(sigma_vm_pu=sv, sigma_va_deg=sa, missing_scale_vm=np.asarray(mv),
                       missing_scale_va=np.asarray(ma), coverage=coverage,
                       rows=int(vm_res.shape[0]))
