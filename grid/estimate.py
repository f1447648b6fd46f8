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
      "warnings": [{"code", "message", ...}, ...],
      "elapsed_ms": 1.23
    }

Standard deviations are null where the method gives none; such an answer always carries
a warning. ``warnings`` says what limits the answer's trust, one entry each, every entry
with a ``code`` and a ``message``:

    input_out_of_range   an input outside the model's training range (``input``,
                         ``feature``, ``value``, ``range`` [lo, hi], ``excess_sigmas``:
                         training standard deviations beyond the range); sigmas widened
    wls_chi2_failed      WLS's chi-square test failed (``objective``, ``threshold``)
    estimates_disagree   auto's P2N2 and WLS answers differ beyond their sigmas
                         (``median_z``); WLS answered
    uncalibrated         the model has no calibration: no sigmas
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import orjson

from grid import _json_kernels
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
        v_pu: complex node voltages in feeder node order, per unit (None with ``polar``:
            then made from it when first read).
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
        warnings: what limits the answer's trust (see the module docstring).
        polar: magnitudes and angles (degrees) as the method computed them, where it
            computed those (the network does); ``vm_pu`` and ``va_deg`` are then these,
            and ``v_pu`` their phasors.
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
    warnings: list[dict[str, Any]] = field(default_factory=list)
    polar: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

    @property
    def vm_pu(self) -> np.ndarray:
        """Magnitudes in p.u."""
        return self.polar[0] if self.polar is not None else np.abs(self.v_pu)

    @property
    def va_deg(self) -> np.ndarray:
        """Angles in degrees."""
        return self.polar[1] if self.polar is not None else np.degrees(np.angle(self.v_pu))

    def to_json(self) -> dict[str, Any]:
        """The estimate JSON (see the module docstring)."""
        # column-wise: the service answers with this on its hot path
        f = self.feeder
        none: list[float | None] = [None] * f.n_nodes
        sv = json_numbers(self.sigma_vm_pu) if self.sigma_vm_pu is not None else none
        sa = json_numbers(self.sigma_va_deg) if self.sigma_va_deg is not None else none
        volts = [
            {"bus": b, "phase": p, "vm_pu": m, "va_deg": a, "sigma_vm_pu": s1, "sigma_va_deg": s2}
            for b, p, m, a, s1, s2 in zip(f.node_bus, f.node_phase, json_numbers(self.vm_pu),
                                          json_numbers(self.va_deg), sv, sa, strict=True)
        ]
        return {
            "feeder": f.name,
            "method_used": self.method,
            "observable": self.observable,
            "reason": self.reason,
            "voltages": volts,
            "wls": self.wls.to_json() if self.wls else None,
            "model": self.model,
            "imputed": list(self.imputed),
            "ignored": list(self.ignored),
            "warnings": list(self.warnings),
            "elapsed_ms": round(float(self.elapsed_ms), 4),
        }

    def warn(self, code: str, message: str, **fields: Any) -> None:
        """Add a warning entry (``code``, ``message`` and the fields, JSON-ready)."""
        self.warnings.append({"code": code, "message": message, **fields})

    def to_json_bytes(self) -> bytes:
        """``orjson.dumps(self.to_json())``, byte for byte, without building the node dicts.

        The service answers with this. The node list is written in one compiled pass
        (:mod:`grid._json_kernels`) into the feeder's text of it (its buses and phases,
        fixed), with each distinct set of sigmas written once while it recurs (a
        network's calibrated ones); a number beyond what that pass writes (below 1e-13
        or from 1e10 on) sends the answer the general way, orjson's text of the
        rounded numbers.
        """
        f = self.feeder
        tpl = _templates(f)
        nodes = tpl.node_list(self.vm_pu, self.va_deg, self.sigma_vm_pu, self.sigma_va_deg)
        head = orjson.dumps({"feeder": f.name, "method_used": self.method,
                             "observable": self.observable, "reason": self.reason})
        tail = orjson.dumps({
            "wls": self.wls.to_json() if self.wls else None,
            "model": self.model,
            "imputed": list(self.imputed),
            "ignored": list(self.ignored),
            "warnings": list(self.warnings),
            "elapsed_ms": round(float(self.elapsed_ms), 4),
        })
        return b"".join((head[:-1], b',"voltages":[', nodes, b"],", tail[1:]))


def _get_v_pu(self: Estimate) -> np.ndarray:
    v = self.__dict__.get("_v_pu")
    if v is None:
        if self.polar is None:
            raise ValueError("an estimate needs v_pu or polar")
        vm, va = self.polar
        v = vm * np.exp(1j * np.radians(va))
        self.__dict__["_v_pu"] = v
    return v


def _set_v_pu(self: Estimate, value: np.ndarray | None) -> None:
    self.__dict__["_v_pu"] = value


# The dataclass's __init__ assigns v_pu through this: a network's estimate, given polar,
# only makes its phasors where something reads them (a batch's JSON never does).
Estimate.v_pu = property(_get_v_pu, _set_v_pu, doc="Complex node voltages, per unit.")  # type: ignore[assignment]


def _texts(*columns: np.ndarray) -> tuple[bytes, ...]:
    """The numbers of the columns as the estimate JSON writes them, row by row."""
    numbers = round_significant(np.stack(columns, axis=1)).ravel()
    return tuple(orjson.dumps(numbers, option=orjson.OPT_SERIALIZE_NUMPY)[1:-1].split(b","))


_NO_SIGMAS = b',"sigma_vm_pu":null,"sigma_va_deg":null}'


@dataclass(frozen=True)
class _Templates:
    """A feeder's node list in the estimate JSON, the text around its numbers.

    ``heads`` holds each node's text up to its magnitude (``{"bus":…,"phase":…,"vm_pu":``,
    a comma before all but the first), one after another, node ``i``'s ending at
    ``head_end[i]``; ``none_tails`` the text after each angle without sigmas. ``general``
    is the whole list with ``%s`` for each of the four numbers of every node, for an
    answer with a number the compiled pass does not write.

    A network's calibrated sigmas are the same in most of its answers: their text, kept
    once they recur, halves the numbers an answer writes (:meth:`tails`).
    """

    heads: np.ndarray
    head_end: np.ndarray
    none_tails: tuple[np.ndarray, np.ndarray]
    general: bytes
    _kept: dict[bytes, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    _seen: dict[bytes, int] = field(default_factory=dict)

    _KEPT = 8  # distinct sigma columns kept written
    _SEEN_KEPT = 256

    def node_list(self, vm: np.ndarray, va: np.ndarray, sigma_vm: np.ndarray | None,
                  sigma_va: np.ndarray | None) -> bytes:
        """The node list's text (without its brackets) for these columns."""
        vm = np.ascontiguousarray(vm, dtype=float)
        va = np.ascontiguousarray(va, dtype=float)
        n = len(self.head_end)
        svm = sva = None
        if sigma_vm is None and sigma_va is None:
            tails: tuple[np.ndarray, np.ndarray] | None = self.none_tails
        else:
            svm, sva = (np.full(n, np.nan) if s is None else np.ascontiguousarray(s, dtype=float)
                        for s in (sigma_vm, sigma_va))
            tails = self.tails(svm, sva)
        if tails is not None:
            out = _json_kernels.write_node_list(self.heads, self.head_end, vm, va, *tails)
            if out.size:
                return out.tobytes()
        if svm is None or sva is None:
            svm = sva = np.full(n, np.nan)
        return self.general % _texts(vm, va, svm, sva)

    def tails(self, svm: np.ndarray, sva: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Each node's text after its angle, and where each ends; None if not writable.

        ``svm`` and ``sva``: the sigma columns (NaN where none). Kept by their bytes once
        they recur, so an answer with other sigmas never gets these.
        """
        n = len(self.head_end)
        key = svm.tobytes() + sva.tobytes()
        kept = self._kept.get(key)
        if kept is not None:
            return kept
        out = np.empty(n * (2 * _json_kernels.NUMBER_MAX_BYTES + 32), dtype=np.uint8)
        tail_end = np.empty(n, dtype=np.int64)
        size = _json_kernels.write_sigma_tails(svm, sva, out, tail_end)
        if size < 0:
            return None
        tails = (out[:size], tail_end)
        seen = self._seen.get(key, 0) + 1
        if seen < 2:  # sigmas of one answer only (WLS's, widened ones): not worth keeping
            if len(self._seen) >= self._SEEN_KEPT:
                self._seen.clear()
            self._seen[key] = seen
            return tails
        if len(self._kept) >= self._KEPT:
            self._kept.clear()
        self._kept[key] = tails
        self._seen.pop(key, None)
        return tails


_TEMPLATES: weakref.WeakKeyDictionary[Feeder, _Templates] = weakref.WeakKeyDictionary()


def _templates(feeder: Feeder) -> _Templates:
    tpl = _TEMPLATES.get(feeder)
    if tpl is None:
        heads = [(b"," if i else b"") + b'{"bus":' + orjson.dumps(b) + b',"phase":'
                 + orjson.dumps(p) + b',"vm_pu":'
                 for i, (b, p) in enumerate(zip(feeder.node_bus, feeder.node_phase,
                                                strict=True))]
        n = len(heads)
        general = b"".join(h.replace(b"%", b"%%") + b'%s,"va_deg":%s,"sigma_vm_pu":%s,'
                           b'"sigma_va_deg":%s}' for h in heads)
        none_tails = (np.frombuffer(_NO_SIGMAS * n, dtype=np.uint8),
                      np.arange(1, n + 1, dtype=np.int64) * len(_NO_SIGMAS))
        tpl = _TEMPLATES.setdefault(feeder, _Templates(
            np.frombuffer(b"".join(heads), dtype=np.uint8),
            np.cumsum([len(h) for h in heads], dtype=np.int64), none_tails, general))
    return tpl


def warm_json(feeder: Feeder) -> None:
    """Load (the first time: compile, some seconds) the node-list writer for a feeder.

    With and without sigmas, writable and read-only (a P2N2 answer's calibrated sigmas),
    so that a server's first answers do not wait for it.
    """
    n = feeder.n_nodes
    ones = np.ones(n)
    fixed = np.full(n, 1e-3)
    fixed.setflags(write=False)
    for sigmas in (None, np.full(n, 1e-3), fixed):
        Estimate(feeder=feeder, v_pu=None, method="p2n2", polar=(ones, ones),  # type: ignore[arg-type]
                 sigma_vm_pu=sigmas, sigma_va_deg=sigmas).to_json_bytes()


SIGNIFICANT_DIGITS = 10


def _f(x: float | None) -> float | None:
    """One number as the estimate JSON writes it: 10 significant digits, None if not finite."""
    if x is None:
        return None
    x = float(x)
    if not np.isfinite(x):
        return None
    return float(f"{x:.10g}")


def round_significant(values: np.ndarray) -> np.ndarray:
    """Every element rounded to 10 significant digits; non-finite ones become NaN.

    Vectorised :func:`_f`: the value is scaled by an exact power of ten, rounded half
    to even and scaled back, which gives the decimal's nearest double, as
    ``float(f"{x:.10g}")`` does, except where the scaling itself moved the value across
    a rounding tie (then one unit of the tenth digit apart: within 1e-9 relative).
    Magnitudes outside 1e-13 to 1e32, where no exact power of ten does, go through
    :func:`_f` one by one.
    """
    a = np.asarray(values, dtype=float)
    exp10 = np.abs(a)
    np.log10(exp10, out=exp10, where=exp10 > 0)  # zeros stay 0: any exponent rounds them
    np.floor(exp10, out=exp10)
    if a.size and exp10.min() >= -13.0 and exp10.max() <= 9.0:  # False if any is not finite
        # the common case, 1e-13 <= |x| < 1e10: scale by 10**(9 - exponent) <= 10**22
        scale = _POW10_UP.take(31 - exp10.astype(np.intp))
        out = np.multiply(a, scale)
        np.round(out, out=out)
        return np.divide(out, scale, out=out)
    places = (SIGNIFICANT_DIGITS - 1) - exp10
    fits = (places >= -22.0) & (places <= 22.0)  # 10**22 is exact; False where not finite
    k = np.where(fits, places, 0.0).astype(np.intp) + 22
    up, down = _POW10_UP.take(k), _POW10_DOWN.take(k)
    out = np.round(a * up / down) * down / up
    if not fits.all():
        for i in np.flatnonzero(~fits):
            r = _f(a.flat[i])
            out.flat[i] = np.nan if r is None else r
    return out


# 10**max(p, 0) and 10**max(-p, 0) for p = -22..22, exact
_POW10_UP = np.array([10.0 ** max(p, 0) for p in range(-22, 23)])
_POW10_DOWN = np.array([10.0 ** max(-p, 0) for p in range(-22, 23)])


def json_numbers(values: np.ndarray) -> list[float | None]:
    """:func:`_f` of every element, as a list (vectorised by :func:`round_significant`)."""
    r = round_significant(values)
    out: list[float | None] = r.tolist()
    bad = ~np.isfinite(r)
    if bad.any():
        for i in np.flatnonzero(bad):
            out[i] = None
    return out
