"""The estimate: what ``dsse estimate`` prints and the service answers.

One JSON shape for every method::

    {
      "feeder": "ieee123",
      "method_used": "wls" | "p2n2",
      "observable": true | false | null,      # null: not checked (p2n2 forced)
      "reason": "why this method answered",
      "voltages": [{"bus", "phase", "vm_pu", "va_deg", "sigma_vm_pu", "sigma_va_deg"}, ...],
      "wls": {"iterations", "objective", "chi2_threshold", "chi2_passed",
              "largest_normalized_residual", "largest_residual_id", "bad_data_removed": [...],
              "converged"} | null,
      "model": {"arch", "version", "sha256", "scenario"} | null,
      "imputed": ["ids of measurements the model expected but did not get", ...],
      "ignored": ["ids the model does not use", ...],
      "elapsed_ms": 1.23
    }

Standard deviations are null where the method gives none.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from grid.feeder import Feeder


@dataclass
class WlsDiagnostics:
    """What a WLS run reports besides the state."""

    iterations: int
    objective: float
    chi2_threshold: float
    chi2_passed: bool
    degrees_of_freedom: int
    largest_normalized_residual: float | None
    largest_residual_id: str | None
    converged: bool = True
    bad_data_removed: list[str] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        """JSON form."""
        return {
            "iterations": self.iterations,
            "objective": _f(self.objective),
            "degrees_of_freedom": self.degrees_of_freedom,
            "chi2_threshold": _f(self.chi2_threshold),
            "chi2_passed": self.chi2_passed,
            "largest_normalized_residual": _f(self.largest_normalized_residual),
            "largest_residual_id": self.largest_residual_id,
            "bad_data_removed": list(self.bad_data_removed),
            "converged": self.converged,
        }


@dataclass
class Estimate:
    """Every node's voltage phasor and how it was obtained.

    Attributes:
        feeder: the feeder.
        v_pu: complex node voltages in feeder node order, per unit.
        method: ``wls`` or ``p2n2``.
        sigma_vm_pu: standard deviation of each magnitude, or None.
        sigma_va_deg: standard deviation of each angle (degrees), or None.
        observable: whether the snapshot made the feeder observable (None: unchecked).
        reason: why this method answered.
        wls: WLS diagnostics where WLS ran.
        model: the neural model's identity where it ran.
        imputed: measurement ids the model expected but did not get.
        ignored: measurement ids the model does not use.
        elapsed_ms: time spent estimating.
    """

    feeder: Feeder
    v_pu: np.ndarray
    method: str
    sigma_vm_pu: np.ndarray | None = None
    sigma_va_deg: np.ndarray | None = None
    observable: bool | None = None
    reason: str = ""
    wls: WlsDiagnostics | None = None
    model: dict[str, Any] | None = None
    imputed: list[str] = field(default_factory=list)
    ignored: list[str] = field(default_factory=list)
    elapsed_ms: float = 0.0

    @property
    def vm_pu(self) -> np.ndarray:
        """Magnitudes in p.u."""
        return np.abs(self.v_pu)

    @property
    def va_deg(self) -> np.ndarray:
        """Angles in degrees."""
        return np.degrees(np.angle(self.v_pu))

    def to_json(self) -> dict[str, Any]:
        """The estimate JSON (see the module docstring)."""
        # column-wise: the service answers with this on its hot path
        none: list[float | None] = [None] * self.feeder.n_nodes
        sv = _fs(self.sigma_vm_pu) if self.sigma_vm_pu is not None else none
        sa = _fs(self.sigma_va_deg) if self.sigma_va_deg is not None else none
        volts = [
            {"bus": b, "phase": p, "vm_pu": m, "va_deg": a, "sigma_vm_pu": s1, "sigma_va_deg": s2}
            for b, p, m, a, s1, s2 in zip(self.feeder.node_bus, self.feeder.node_phase,
                                          _fs(self.vm_pu), _fs(self.va_deg), sv, sa, strict=True)
        ]
        return {
            "feeder": self.feeder.name,
            "method_used": self.method,
            "observable": self.observable,
            "reason": self.reason,
            "voltages": volts,
            "wls": self.wls.to_json() if self.wls else None,
            "model": self.model,
            "imputed": list(self.imputed),
            "ignored": list(self.ignored),
            "elapsed_ms": round(float(self.elapsed_ms), 4),
        }


def _f(x: float | None) -> float | None:
    if x is None:
        return None
    x = float(x)
    if not np.isfinite(x):
        return None
    return float(f"{x:.10g}")


def _fs(values: np.ndarray) -> list[float | None]:
    """:func:`_f` of every element."""
    a = np.asarray(values, dtype=float)
    if np.isfinite(a).all():
        return [float(f"{x:.10g}") for x in a.tolist()]
    return [_f(x) for x in a.tolist()]
