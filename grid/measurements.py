"""The measurement model: scenarios, measurement plans, noise, and snapshot validation.

A *scenario* (YAML) says which meters exist and how accurate they are. Applied to a
feeder it gives a *measurement plan*: the ordered list of measurements with their ids,
kinds, locations and standard deviations. A plan turns simulated truth into noisy
measurement values (vectorised over many steps) and into snapshot JSON, and parses a
snapshot back into values, checking every field against the feeder.

Every measurement kind has a fixed set of *channels* (scalar values)::

    voltage_phasor     vm_pu, va_deg      PMU voltage at a bus phase
    current_phasor     i_a, ia_deg        PMU branch current at a bus phase
    power              p_kw, q_kvar       load power (smart meter or pseudo)
    zero_injection     (none)             a bus with no load: every node injects 0
    voltage_magnitude  vm_pu              a voltmeter at a bus phase
    tap_position       tap                a regulator's position, steps from neutral
    capacitor_state    closed             a capacitor's closed steps (true/false for one)
    switch_state       closed             a switch closed (true) or open (false)

The last three are *discrete* measurements, as SCADA telemeters them: exact, no sigma.
They say the feeder's state (:class:`grid.feeder.FeederState`), whose admittance the
estimators use; an element the snapshot does not report is taken in its imported state.

Errors follow the paper: maximum error = 3 sigma; PMU errors are relative in magnitude
and absolute in angle; power errors are relative to the value. The sigma a snapshot
carries is computed from the measured value (as an operator would), never the truth.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from grid.errors import FeederError, InvalidMeasurement, InvalidScenario
from grid.feeder import PHASES, Feeder, FeederState

DISCRETE_KINDS = ("tap_position", "capacitor_state", "switch_state")
KINDS = ("voltage_phasor", "current_phasor", "power", "zero_injection", "voltage_magnitude",
         *DISCRETE_KINDS)
CHANNELS: dict[str, tuple[str, ...]] = {
    "voltage_phasor": ("vm_pu", "va_deg"),
    "current_phasor": ("i_a", "ia_deg"),
    "power": ("p_kw", "q_kvar"),
    "zero_injection": (),
    "voltage_magnitude": ("vm_pu",),
    "tap_position": ("tap",),
    "capacitor_state": ("closed",),
    "switch_state": ("closed",),
}
SIGMA_KEYS: dict[str, tuple[str, ...]] = {
    **{k: tuple(f"sigma_{c}" for c in v) for k, v in CHANNELS.items()},
    "zero_injection": ("sigma_i_pu",),  # each node's real and imaginary injection
    **{k: () for k in DISCRETE_KINDS},
}
_STATE_KIND = {"tap_position": "tap", "capacitor_state": "capacitor", "switch_state": "switch"}
SOURCES = ("smart_meter", "pseudo")
MAX_MEASUREMENTS = 10_000
# floors keep weights finite where a value is (nearly) zero
_MIN_SIGMA_KW = 1e-3
_MIN_SIGMA_A = 1e-3


@dataclass(frozen=True)
class Accuracy:
    """Maximum errors of one meter class; sigma = max_error / sigma_per_max_error."""

    magnitude: float
    angle_rad: float = 0.0


@dataclass(frozen=True)
class Scenario:
    """Which meters a snapshot has and how accurate they are.

    Attributes:
        name: scenario name.
        description: one paragraph for people.
        pmu_buses: buses with a PMU; the feeder's own when None.
        pmu_voltage: PMU voltage accuracy (relative magnitude, absolute angle in rad).
        pmu_current: PMU current accuracy.
        smart_meter: relative maximum error of smart-meter P/Q.
        pseudo: relative maximum error of pseudo P/Q.
        smart_meter_loads: loads with a smart meter; all others get pseudo values.
        removed_loads: loads with no power measurement at all.
        zero_injection: maximum error of a zero-injection measurement, relative to 1 p.u.
            current (1 MVA base).
        voltage_magnitude_nodes: ``bus.phase`` nodes with a voltmeter.
        voltage_magnitude: their relative maximum error.
        sigma_per_max_error: how many sigmas the maximum error is.
    """

    name: str
    description: str = ""
    pmu_buses: tuple[str, ...] | None = None
    pmu_voltage: Accuracy = Accuracy(0.01, 0.01)
    pmu_current: Accuracy = Accuracy(0.01, 0.01)
    smart_meter: float = 0.02
    pseudo: float = 0.30
    smart_meter_loads: tuple[str, ...] = ()
    removed_loads: tuple[str, ...] = ()
    zero_injection: float = 1e-5
    voltage_magnitude_nodes: tuple[str, ...] = ()
    voltage_magnitude: float = 0.01
    sigma_per_max_error: float = 3.0

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], where: str = "scenario") -> Scenario:
        """Build a scenario from its YAML mapping, gathering every problem.

        Raises:
            InvalidScenario: unknown keys, wrong types or non-positive errors.
        """
        problems: list[str] = []
        known = {"name", "description", "pmu", "loads", "zero_injection", "voltage_magnitude",
                 "sigma_per_max_error"}
        for k in data:
            if k not in known:
                problems.append(f"unknown key {k!r}")
        pmu = data.get("pmu", {}) or {}
        loads = data.get("loads", {}) or {}
        zi = data.get("zero_injection", {}) or {}
        vmag = data.get("voltage_magnitude", {}) or {}

        def num(m: Mapping[str, Any], key: str, default: float, label: str) -> float:
            v = m.get(key, default)
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v) \
                    or v <= 0:
                problems.append(f"{label}.{key} must be a positive number, got {v!r}")
                return default
            return float(v)

        def names(m: Mapping[str, Any], key: str, label: str) -> tuple[str, ...]:
            v = m.get(key, []) or []
            if not isinstance(v, list):
                problems.append(f"{label}.{key} must be a list")
                return ()
            return tuple(str(x) for x in v)

        pv = pmu.get("voltage", {}) or {}
        pc = pmu.get("current", {}) or {}
        sc = cls(
            name=str(data.get("name", where)),
            description=str(data.get("description", "")),
            pmu_buses=tuple(str(b) for b in pmu["buses"]) if pmu.get("buses") else None,
            pmu_voltage=Accuracy(num(pv, "max_error", 0.01, "pmu.voltage"),
                                 num(pv, "max_error_angle_rad", 0.01, "pmu.voltage")),
            pmu_current=Accuracy(num(pc, "max_error", 0.01, "pmu.current"),
                                 num(pc, "max_error_angle_rad", 0.01, "pmu.current")),
            smart_meter=num(loads.get("smart_meter", {}) or {}, "max_error", 0.02,
                            "loads.smart_meter"),
            pseudo=num(loads.get("pseudo", {}) or {}, "max_error", 0.30, "loads.pseudo"),
            smart_meter_loads=names(loads.get("smart_meter", {}) or {}, "loads",
                                    "loads.smart_meter"),
            removed_loads=names(loads, "removed", "loads"),
            zero_injection=num(zi, "max_error", 1e-5, "zero_injection"),
            voltage_magnitude_nodes=names(vmag, "nodes", "voltage_magnitude"),
            voltage_magnitude=num(vmag, "max_error", 0.01, "voltage_magnitude"),
            sigma_per_max_error=num(data, "sigma_per_max_error", 3.0, "scenario"),
        )
        if problems:
            raise InvalidScenario(f"{where}: " + "; ".join(problems))
        return sc

    def to_dict(self) -> dict[str, Any]:
        """The scenario as its YAML mapping."""
        return {
            "name": self.name,
            "description": self.description,
            "sigma_per_max_error": self.sigma_per_max_error,
            "pmu": {
                **({"buses": list(self.pmu_buses)} if self.pmu_buses else {}),
                "voltage": {"max_error": self.pmu_voltage.magnitude,
                            "max_error_angle_rad": self.pmu_voltage.angle_rad},
                "current": {"max_error": self.pmu_current.magnitude,
                            "max_error_angle_rad": self.pmu_current.angle_rad},
            },
            "loads": {
                "smart_meter": {"max_error": self.smart_meter,
                                "loads": list(self.smart_meter_loads)},
                "pseudo": {"max_error": self.pseudo},
                "removed": list(self.removed_loads),
            },
            "zero_injection": {"max_error": self.zero_injection},
            "voltage_magnitude": {"max_error": self.voltage_magnitude,
                                  "nodes": list(self.voltage_magnitude_nodes)},
        }


BUILTIN = {"1": "scenario-1", "2": "scenario-2", "3": "scenario-3"}


def builtin_scenarios() -> list[str]:
    """Names of the scenarios shipped with the package."""
    return sorted(p.name.removesuffix(".yaml")
                  for p in resources.files("grid.scenarios").iterdir()
                  if p.name.endswith(".yaml"))


def load_scenario(spec: str | Path) -> Scenario:
    """A scenario by number (``1``), shipped name (``scenario-1``) or YAML path.

    Raises:
        InvalidScenario: no such scenario, or the file is malformed.
    """
    s = str(spec)
    name = BUILTIN.get(s, s)
    path = Path(s)
    if path.suffix in (".yaml", ".yml") and path.is_file():
        text, where = path.read_text(), str(path)
    else:
        res = resources.files("grid.scenarios") / f"{name}.yaml"
        if not res.is_file():
            raise InvalidScenario(
                f"no scenario {s!r}: give 1, 2, 3, one of {builtin_scenarios()} or a YAML file")
        text, where = res.read_text(), name
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise InvalidScenario(f"{where} is not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise InvalidScenario(f"{where} does not hold a mapping")
    return Scenario.from_dict(data, where)


@dataclass(frozen=True)
class PlannedMeasurement:
    """One measurement of a plan.

    Attributes:
        id: unique id, e.g. ``pmu-149-va``.
        kind: one of :data:`KINDS`.
        bus: bus where it is taken.
        phase: phase letter for phase measurements, else None.
        element: branch for current phasors, load name for power measurements.
        source: ``smart_meter`` or ``pseudo`` for power measurements.
        rel_sigma: relative standard deviation (magnitude, power, zero injection in p.u.).
        angle_sigma_deg: angle standard deviation in degrees for phasors.
        nodes: node indices it concerns.
        truth_column: column into the truth array it is drawn from (voltages, currents or
            loads, by kind).
    """

    id: str
    kind: str
    bus: str
    phase: str | None = None
    element: str | None = None
    source: str | None = None
    rel_sigma: float = 0.0
    angle_sigma_deg: float = 0.0
    nodes: tuple[int, ...] = ()
    truth_column: int = -1

    @property
    def channels(self) -> tuple[str, ...]:
        """Names of the scalar values this measurement carries."""
        return CHANNELS[self.kind]


@dataclass
class Measurement:
    """A measurement read from a snapshot, resolved against the feeder.

    Attributes:
        id: the snapshot's id.
        kind: one of :data:`KINDS`.
        bus: bus name.
        phase: phase letter for phase measurements.
        element: branch (current) or load (power) name as the feeder spells it.
        source: power source.
        values: channel values in :data:`CHANNELS` order.
        sigmas: their standard deviations, same units.
        nodes: node indices it concerns.
    """

    id: str
    kind: str
    bus: str
    phase: str | None
    element: str | None
    source: str | None
    values: tuple[float, ...]
    sigmas: tuple[float, ...]
    nodes: tuple[int, ...] = ()

    def to_json(self) -> dict[str, Any]:
        """The measurement in snapshot JSON form."""
        d: dict[str, Any] = {"id": self.id, "type": self.kind}
        if self.kind in DISCRETE_KINDS:
            d["element"] = self.element
            key = CHANNELS[self.kind][0]
            v = self.values[0]
            d[key] = int(v) if self.kind != "switch_state" else bool(v)
            return d
        if self.kind == "power":
            d["load"] = self.element
        else:
            d["bus"] = self.bus
        if self.kind == "current_phasor":
            d["element"] = self.element
        if self.phase is not None:
            d["phase"] = self.phase
        for c, v in zip(CHANNELS[self.kind], self.values, strict=True):
            d[c] = v
        if self.kind == "power":
            d["source"] = self.source
        for c, s in zip(SIGMA_KEYS[self.kind], self.sigmas, strict=True):
            d[c] = s
        return d


class LayoutKey(tuple):  # type: ignore[type-arg]
    """A layout's ``(id, kind, bus, phase, element)`` per measurement, interned, its hash kept.

    Equal to the plain tuple (and hashing as it does), but made once per layout: hashing
    the 146 measurements of an IEEE 123 snapshot took 6 µs and comparing two equal keys
    12 µs, three times in each WLS estimator look-up. Equal keys are one object
    (:func:`layout_key_of`), so that look-ups compare them by identity.
    """

    _hash: int

    def __new__(cls, items: Iterable[tuple[Any, ...]]) -> LayoutKey:
        """The key of these per-measurement tuples (not interned: :func:`layout_key_of`)."""
        self = super().__new__(cls, items)
        self._hash = tuple.__hash__(self)
        return self

    def __hash__(self) -> int:
        return self._hash

    def __reduce__(self) -> tuple[Any, ...]:
        # a string's hash differs between processes: made afresh, and interned, on loading
        return layout_key_of, (tuple(self),)


_INTERNED: dict[LayoutKey, LayoutKey] = {}
_INTERNED_MAX = 4096  # distinct layouts kept interned; beyond, they start again


def layout_key_of(items: Iterable[tuple[Any, ...]]) -> LayoutKey:
    """The interned :class:`LayoutKey` of these per-measurement tuples."""
    key = LayoutKey(items)
    if len(_INTERNED) >= _INTERNED_MAX:
        _INTERNED.clear()
    return _INTERNED.setdefault(key, key)


class MeasurementLayout:
    """A snapshot's measurements without their numbers: ids, kinds and places, in order.

    What every snapshot from one SCADA configuration shares. Built from resolved
    measurements (parsed ones, or anything with the same fields); the numbers of one
    snapshot go with it in a :class:`MeasurementBlock`.

    Layouts compare and hash by identity: a parser interns them, so the snapshots of one
    configuration share one object, and consumers (the P2N2 encoder, the WLS estimator
    cache) key what they derive from a layout by the object itself.

    Attributes:
        ids, kinds, buses, phases, elements, sources, nodes: per measurement, as in
            :class:`Measurement`.
        key: ``(id, kind, bus, phase, element)`` per measurement (``grid.wls.layout_key``).
        value_offsets: where each measurement's channel values start in a row of values
            (one more entry than measurements: the row's length last).
        sigma_offsets: the same for its sigmas (:data:`SIGMA_KEYS` order).
    """

    def __init__(self, measurements: Sequence[Measurement]) -> None:
        self.ids: tuple[str, ...] = tuple(m.id for m in measurements)
        self.kinds: tuple[str, ...] = tuple(m.kind for m in measurements)
        self.buses: tuple[str, ...] = tuple(m.bus for m in measurements)
        self.phases: tuple[str | None, ...] = tuple(m.phase for m in measurements)
        self.elements: tuple[str | None, ...] = tuple(m.element for m in measurements)
        self.sources: tuple[str | None, ...] = tuple(m.source for m in measurements)
        self.nodes: tuple[tuple[int, ...], ...] = tuple(m.nodes for m in measurements)
        self.key: LayoutKey = layout_key_of(zip(
            self.ids, self.kinds, self.buses, self.phases, self.elements, strict=True))
        self.value_offsets: tuple[int, ...] = _offsets(len(CHANNELS[k]) for k in self.kinds)
        self.sigma_offsets: tuple[int, ...] = _offsets(len(SIGMA_KEYS[k]) for k in self.kinds)

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def n_values(self) -> int:
        """Channel values in one snapshot of this layout."""
        return self.value_offsets[-1]

    @property
    def n_sigmas(self) -> int:
        """Sigmas in one snapshot of this layout."""
        return self.sigma_offsets[-1]

    def channel_labels(self) -> list[tuple[str, str]]:
        """(measurement id, channel) of every value of a row, in order."""
        return [(mid, c) for mid, kind in zip(self.ids, self.kinds, strict=True)
                for c in CHANNELS[kind]]

    def sigma_labels(self) -> list[tuple[str, str]]:
        """(measurement id, sigma key) of every sigma of a row, in order."""
        return [(mid, s) for mid, kind in zip(self.ids, self.kinds, strict=True)
                for s in SIGMA_KEYS[kind]]

    def block(self, values: np.ndarray, sigmas: np.ndarray) -> MeasurementBlock:
        """One snapshot of this layout from its rows of values and sigmas."""
        return MeasurementBlock(self, values, sigmas)


def _offsets(counts: Iterable[int]) -> tuple[int, ...]:
    out = [0]
    for c in counts:
        out.append(out[-1] + c)
    return tuple(out)


class MeasurementBlock(Sequence[Measurement]):
    """One snapshot's measurements as a layout and two rows of numbers.

    A sequence of :class:`Measurement` (built on first access, then kept), equal to the
    list :func:`parse_snapshot` gives for the same snapshot. Consumers that know the
    layout read :attr:`values` and :attr:`sigmas` directly and never build the objects.

    Args:
        layout: the measurements' layout.
        values: every channel value, in layout order (``layout.n_values`` floats).
        sigmas: every sigma, in layout order (``layout.n_sigmas`` floats, all resolved).
    """

    __slots__ = ("_items", "layout", "sigmas", "values")

    def __init__(self, layout: MeasurementLayout, values: np.ndarray, sigmas: np.ndarray) -> None:
        self.layout = layout
        self.values = values
        self.sigmas = sigmas
        self._items: list[Measurement] | None = None

    def _materialise(self) -> list[Measurement]:
        items = self._items
        if items is None:
            lay = self.layout
            vals, sigs = self.values.tolist(), self.sigmas.tolist()
            vo, so = lay.value_offsets, lay.sigma_offsets
            items = [Measurement(lay.ids[k], lay.kinds[k], lay.buses[k], lay.phases[k],
                                 lay.elements[k], lay.sources[k], tuple(vals[vo[k]:vo[k + 1]]),
                                 tuple(sigs[so[k]:so[k + 1]]), lay.nodes[k])
                     for k in range(len(lay.ids))]
            self._items = items
        return items

    def __len__(self) -> int:
        return len(self.layout.ids)

    def __getitem__(self, index: Any) -> Any:
        return self._materialise()[index]

    def __iter__(self) -> Iterator[Measurement]:
        return iter(self._materialise())

    def __eq__(self, other: object) -> bool:
        if isinstance(other, MeasurementBlock | list | tuple):
            return self._materialise() == list(other)
        return NotImplemented

    def __repr__(self) -> str:
        return f"MeasurementBlock({len(self)} measurements)"


@dataclass
class MeasurementPlan:
    """The measurements a scenario gives on a feeder, in a fixed order."""

    feeder: Feeder
    scenario: Scenario
    measurements: list[PlannedMeasurement] = field(default_factory=list)

    @property
    def ids(self) -> list[str]:
        """Measurement ids in plan order."""
        return [m.id for m in self.measurements]

    @property
    def channel_labels(self) -> list[tuple[str, str]]:
        """(measurement id, channel) for every scalar value, in plan order."""
        return [(m.id, c) for m in self.measurements for c in m.channels]

    def by_id(self) -> dict[str, PlannedMeasurement]:
        """Plan measurements keyed by id."""
        return {m.id: m for m in self.measurements}

    def describe(self) -> list[dict[str, Any]]:
        """Every planned measurement with kind, location and default sigma (JSON-ready)."""
        out = []
        for m in self.measurements:
            d: dict[str, Any] = {"id": m.id, "type": m.kind, "bus": m.bus}
            if m.phase:
                d["phase"] = m.phase
            if m.element:
                d["load" if m.kind == "power" else "element"] = m.element
            if m.source:
                d["source"] = m.source
            d["channels"] = list(m.channels)
            d["rel_sigma"] = m.rel_sigma
            if m.kind in ("voltage_phasor", "current_phasor"):
                d["angle_sigma_deg"] = m.angle_sigma_deg
            out.append(d)
        return out

    # --- drawing measurements from truth -------------------------------------------------

    def sample(
        self,
        voltages_pu: np.ndarray,
        pmu_currents_a: np.ndarray,
        load_p_kw: np.ndarray,
        load_q_kvar: np.ndarray,
        rng: np.random.Generator | None,
        states: Mapping[str, np.ndarray | None] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Measured values and their sigmas for many steps at once.

        Args:
            voltages_pu: (steps, nodes) complex truth.
            pmu_currents_a: (steps, k) complex PMU currents.
            load_p_kw: (steps, loads) load powers.
            load_q_kvar: (steps, loads).
            rng: noise generator; None draws no noise (noiseless values, same sigmas).
            states: the truth's discrete states, ``{"taps", "capacitors", "switches"}``
                each (steps, elements); missing ones are the feeder's imported state.

        Returns:
            (values, sigmas), both (steps, channels) in :attr:`channel_labels` order.
        """
        v = np.atleast_2d(voltages_pu)
        cur = np.atleast_2d(pmu_currents_a)
        p = np.atleast_2d(load_p_kw)
        q = np.atleast_2d(load_q_kvar)
        steps = v.shape[0]
        cols: list[np.ndarray] = []
        sig: list[np.ndarray] = []

        def noise(shape_scale: np.ndarray, s: float) -> np.ndarray:
            if rng is None:
                return np.zeros_like(shape_scale)
            return rng.standard_normal(shape_scale.shape) * s

        for m in self.measurements:
            if m.kind in ("voltage_phasor", "current_phasor", "voltage_magnitude"):
                z = v[:, m.truth_column] if m.kind != "current_phasor" else cur[:, m.truth_column]
                mag = np.abs(z)
                mag_m = mag * (1.0 + noise(mag, m.rel_sigma))
                sig_mag = np.maximum(np.abs(mag_m) * m.rel_sigma,
                                     _MIN_SIGMA_A if m.kind == "current_phasor" else 1e-9)
                cols.append(mag_m)
                sig.append(sig_mag)
                if m.kind != "voltage_magnitude":
                    ang = np.degrees(np.angle(z))
                    cols.append(ang + noise(ang, m.angle_sigma_deg))
                    sig.append(np.full(steps, m.angle_sigma_deg))
            elif m.kind == "power":
                for arr in (p[:, m.truth_column], q[:, m.truth_column]):
                    measured = arr * (1.0 + noise(arr, m.rel_sigma))
                    cols.append(measured)
                    sig.append(np.maximum(np.abs(measured) * m.rel_sigma, _MIN_SIGMA_KW))
            elif m.kind in DISCRETE_KINDS:
                key = {"tap_position": "taps", "capacitor_state": "capacitors",
                       "switch_state": "switches"}[m.kind]
                arr = (states or {}).get(key)
                if arr is None:
                    default = self.feeder.default_state
                    val = float({"taps": default.taps, "capacitors": default.capacitors,
                                 "switches": default.switches}[key][m.truth_column])
                    cols.append(np.full(steps, val))
                else:
                    cols.append(np.atleast_2d(arr)[:, m.truth_column].astype(float))
                sig.append(np.zeros(steps))
        if not cols:
            return np.zeros((steps, 0)), np.zeros((steps, 0))
        return np.stack(cols, axis=1), np.stack(sig, axis=1)

    def zero_injection_sigma_pu(self) -> float:
        """Sigma of each zero-injection current component, p.u. of the 1 MVA base."""
        return self.scenario.zero_injection / self.scenario.sigma_per_max_error

    def to_measurements(self, values: np.ndarray, sigmas: np.ndarray) -> list[Measurement]:
        """One step's values (from :meth:`sample`) as :class:`Measurement` objects."""
        out: list[Measurement] = []
        k = 0
        for m in self.measurements:
            n = len(m.channels)
            sg: tuple[float, ...] = tuple(float(s) for s in sigmas[k:k + n])
            if m.kind == "zero_injection":
                sg = (self.zero_injection_sigma_pu(),)
            elif m.kind in DISCRETE_KINDS:
                sg = ()
            out.append(Measurement(
                id=m.id, kind=m.kind, bus=m.bus, phase=m.phase, element=m.element,
                source=m.source, values=tuple(float(x) for x in values[k:k + n]),
                sigmas=sg, nodes=m.nodes))
            k += n
        return out

    def snapshot_json(self, values: np.ndarray, sigmas: np.ndarray) -> list[dict[str, Any]]:
        """One step's values as the snapshot's ``measurements`` list."""
        out = []
        for meas in self.to_measurements(values, sigmas):
            d = meas.to_json()
            for key in list(d):
                if isinstance(d[key], float):
                    d[key] = _round(d[key])
            out.append(d)
        return out

    # --- reading a snapshot --------------------------------------------------------------

    def values_from(self, measurements: Sequence[Measurement]) -> tuple[np.ndarray, np.ndarray]:
        """Channel values in plan order from parsed measurements, and a presence mask.

        Measurements not in the plan are ignored here (the caller decides whether that
        is an error); missing ones are NaN with mask False.
        """
        pos: dict[str, int] = {}
        k = 0
        for m in self.measurements:
            pos[m.id] = k
            k += len(m.channels)
        vals = np.full(k, np.nan)
        present = np.zeros(k, dtype=bool)
        for meas in measurements:
            j = pos.get(meas.id)
            if j is None:
                continue
            n = len(meas.values)
            vals[j:j + n] = meas.values
            present[j:j + n] = True
        return vals, present


def _round(x: float) -> float:
    return float(f"{x:.10g}")


def make_plan(feeder: Feeder, scenario: Scenario) -> MeasurementPlan:
    """The measurement plan of a scenario on a feeder.

    Raises:
        InvalidScenario: the scenario names buses, loads or nodes the feeder lacks.
    """
    problems: list[str] = []
    sig = scenario.sigma_per_max_error
    pmu_buses = list(scenario.pmu_buses) if scenario.pmu_buses else [p.bus for p in feeder.pmus]
    pmu_by_bus = {p.bus: p for p in feeder.pmus}
    for b in pmu_buses:
        if b not in feeder.bus_nodes:
            problems.append(f"PMU bus {b!r} is not a bus of feeder {feeder.name}")
    loads_lower = {ld.name.lower(): ld for ld in feeder.loads}
    for lst, label in ((scenario.smart_meter_loads, "smart_meter"),
                       (scenario.removed_loads, "removed")):
        for name in lst:
            if name.lower() not in loads_lower:
                problems.append(f"{label} load {name!r} is not a load of feeder {feeder.name}")
    for node in scenario.voltage_magnitude_nodes:
        if node not in feeder.node_index:
            problems.append(f"voltage_magnitude node {node!r} is not a node of {feeder.name}")
    if problems:
        raise InvalidScenario(f"{scenario.name}: " + "; ".join(problems))

    from grid.feeder import Branch

    plan: list[PlannedMeasurement] = []
    col = 0
    current_cols: dict[tuple[str, str, str], int] = {}
    for pmu in feeder.pmus:
        for name in pmu.branches:
            br: Branch = feeder.branch(name)
            nodes = br.nodes1 if br.bus1 == pmu.bus else br.nodes2
            for n in nodes:
                current_cols[(pmu.bus, br.name, feeder.node_phase[n])] = col
                col += 1
    for b in pmu_buses:
        for n in feeder.bus_nodes[b]:
            ph = feeder.node_phase[n]
            plan.append(PlannedMeasurement(
                id=f"pmu-{b}-v{ph}", kind="voltage_phasor", bus=b, phase=ph,
                rel_sigma=scenario.pmu_voltage.magnitude / sig,
                angle_sigma_deg=math.degrees(scenario.pmu_voltage.angle_rad / sig),
                nodes=(n,), truth_column=n))
    for b in pmu_buses:
        pmu = pmu_by_bus.get(b)
        if pmu is None:
            continue
        for name in pmu.branches:
            br = feeder.branch(name)
            nodes = br.nodes1 if br.bus1 == b else br.nodes2
            short = br.name.split(".", 1)[1]
            for n in nodes:
                ph = feeder.node_phase[n]
                plan.append(PlannedMeasurement(
                    id=f"pmu-{b}-{short}-i{ph}", kind="current_phasor", bus=b, phase=ph,
                    element=br.name, rel_sigma=scenario.pmu_current.magnitude / sig,
                    angle_sigma_deg=math.degrees(scenario.pmu_current.angle_rad / sig),
                    nodes=tuple(br.nodes), truth_column=current_cols[(b, br.name, ph)]))
    removed = {x.lower() for x in scenario.removed_loads}
    smart = {x.lower() for x in scenario.smart_meter_loads}
    for k, ld in enumerate(feeder.loads):
        if ld.name.lower() in removed:
            continue
        is_sm = ld.name.lower() in smart
        plan.append(PlannedMeasurement(
            id=f"load-{ld.name}", kind="power", bus=ld.bus, element=ld.name,
            source="smart_meter" if is_sm else "pseudo",
            rel_sigma=(scenario.smart_meter if is_sm else scenario.pseudo) / sig,
            nodes=ld.nodes, truth_column=k))
    for b in feeder.zero_injection_buses:
        plan.append(PlannedMeasurement(
            id=f"zi-{b}", kind="zero_injection", bus=b,
            rel_sigma=scenario.zero_injection / sig, nodes=tuple(feeder.bus_nodes[b])))
    for node in scenario.voltage_magnitude_nodes:
        n = feeder.node_index[node]
        b, ph = node.rsplit(".", 1)
        plan.append(PlannedMeasurement(
            id=f"vm-{b}-{ph}", kind="voltage_magnitude", bus=b, phase=ph,
            rel_sigma=scenario.voltage_magnitude / sig, nodes=(n,), truth_column=n))
    # what SCADA telemeters of the feeder's state: every regulator and switch, and each
    # capacitor a control switches (a fixed bank keeps its imported state unless a
    # snapshot says otherwise: the paper's lab feeder has fixed banks and no states)
    for k, r in enumerate(feeder.regulators):
        plan.append(PlannedMeasurement(id=f"tap-{r.name.split('.', 1)[-1]}",
                                       kind="tap_position", bus=r.bus, element=r.name,
                                       truth_column=k))
    for k, c in enumerate(feeder.capacitors):
        if not c.controlled:
            continue
        plan.append(PlannedMeasurement(id=f"cap-{c.name.split('.', 1)[-1]}",
                                       kind="capacitor_state", bus=c.bus, element=c.name,
                                       nodes=c.nodes, truth_column=k))
    for k, sw in enumerate(feeder.switches):
        plan.append(PlannedMeasurement(id=f"sw-{sw.name.split('.', 1)[-1]}",
                                       kind="switch_state", bus=sw.bus1, element=sw.name,
                                       truth_column=k))
    return MeasurementPlan(feeder=feeder, scenario=scenario, measurements=plan)


# --- snapshot parsing ---------------------------------------------------------------------


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def parse_snapshot(
    feeder: Feeder,
    body: Any,
    defaults: MeasurementPlan | None = None,
    max_measurements: int = MAX_MEASUREMENTS,
) -> list[Measurement]:
    """Validate a snapshot body against the feeder and resolve every measurement.

    Every problem is gathered before raising. Sigmas missing from a measurement are
    taken from ``defaults`` (the plan of the model's scenario) where it knows the id or
    the same kind of measurement, else from scenario 1's accuracies.

    Args:
        feeder: the feeder the snapshot is for.
        body: the decoded JSON: ``{"measurements": [...]}``.
        defaults: plan whose sigmas apply where the snapshot gives none.
        max_measurements: refuse larger snapshots.

    Raises:
        InvalidMeasurement: with one line per problem.
    """
    problems: list[str] = []
    if not isinstance(body, Mapping) or not isinstance(body.get("measurements"), list):
        raise InvalidMeasurement(["body must be an object with a 'measurements' list"])
    items = body["measurements"]
    if len(items) > max_measurements:
        raise InvalidMeasurement(
            [f"too many measurements: {len(items)} > limit {max_measurements}"])
    if not items:
        raise InvalidMeasurement(["snapshot has no measurements"])
    plan_by_id = defaults.by_id() if defaults else {}
    default_sc = defaults.scenario if defaults else Scenario(name="default")
    seen: set[str] = set()
    out: list[Measurement] = []
    for k, item in enumerate(items):
        where = f"measurements[{k}]"
        if not isinstance(item, Mapping):
            problems.append(f"{where} is not an object")
            continue
        mid = item.get("id")
        if not isinstance(mid, str) or not mid:
            problems.append(f"{where}: 'id' must be a non-empty string")
            mid = f"#{k}"
        else:
            where = f"measurement {mid!r}"
            if mid in seen:
                problems.append(f"{where}: duplicate id")
            seen.add(mid)
        kind = item.get("type")
        if kind not in KINDS:
            problems.append(f"{where}: unknown type {kind!r}; expected one of {', '.join(KINDS)}")
            continue
        before = len(problems)
        if kind in DISCRETE_KINDS:
            m = _parse_discrete(feeder, item, mid, kind, where, problems)
            if m is not None and len(problems) == before:
                out.append(m)
            continue
        vals: list[float] = []
        for c in CHANNELS[kind]:
            v = item.get(c)
            if v is None:
                problems.append(f"{where}: missing {c!r}")
            elif not _is_number(v) or not math.isfinite(v):
                problems.append(f"{where}: {c!r} must be a finite number, got {v!r}")
            else:
                vals.append(float(v))
        if kind in ("voltage_phasor", "voltage_magnitude", "current_phasor") and vals \
                and vals[0] < 0:
            problems.append(f"{where}: magnitude {CHANNELS[kind][0]!r} must not be negative")
        sigmas: list[float | None] = []
        for sk in SIGMA_KEYS[kind]:
            s = item.get(sk)
            if s is None:
                sigmas.append(None)
            elif not _is_number(s) or not math.isfinite(s) or s <= 0:
                problems.append(f"{where}: {sk!r} must be a positive finite number, got {s!r}")
                sigmas.append(None)
            else:
                sigmas.append(float(s))
        bus = item.get("bus")
        phase = item.get("phase")
        element: str | None = None
        source: str | None = None
        nodes: tuple[int, ...] = ()
        if kind == "power":
            lname = item.get("load")
            ld = feeder.load_by_name.get(str(lname).lower()) if isinstance(lname, str) else None
            if ld is None:
                problems.append(f"{where}: unknown load {lname!r}")
            else:
                element, bus, nodes = ld.name, ld.bus, ld.nodes
            source = item.get("source", "pseudo")
            if source not in SOURCES:
                problems.append(f"{where}: source must be one of {', '.join(SOURCES)}, "
                                f"got {source!r}")
        else:
            if not isinstance(bus, str) or bus.lower() not in feeder.bus_nodes:
                problems.append(f"{where}: unknown bus {bus!r}")
                bus = None
            else:
                bus = bus.lower()
            if kind == "zero_injection":
                if bus is not None:
                    nodes = tuple(feeder.bus_nodes[bus])
                    if any(ld.bus == bus for ld in feeder.loads):
                        problems.append(f"{where}: bus {bus!r} has a load, it cannot be a "
                                        f"zero-injection bus")
            else:
                if phase not in PHASES:
                    problems.append(f"{where}: phase must be one of a, b, c, got {phase!r}")
                elif bus is not None:
                    if f"{bus}.{phase}" not in feeder.node_index:
                        problems.append(f"{where}: bus {bus!r} has no phase {phase!r}")
                    else:
                        nodes = (feeder.node_index[f"{bus}.{phase}"],)
            if kind == "current_phasor":
                ename = item.get("element")
                try:
                    br = feeder.branch(str(ename)) if isinstance(ename, str) else None
                except KeyError:
                    br = None
                if br is None:
                    problems.append(f"{where}: unknown element {ename!r}")
                else:
                    element = br.name
                    if bus is not None and bus not in (br.bus1, br.bus2):
                        problems.append(f"{where}: element {br.name} does not touch bus {bus!r}")
                    elif bus is not None and phase in PHASES:
                        term = br.nodes1 if br.bus1 == bus else br.nodes2
                        if not any(feeder.node_phase[n] == phase for n in term):
                            problems.append(f"{where}: element {br.name} has no phase {phase!r}")
                        nodes = tuple(br.nodes)
        if len(problems) > before:
            continue
        resolved = _default_sigmas(kind, vals, sigmas, plan_by_id.get(mid), default_sc)
        out.append(Measurement(id=mid, kind=kind, bus=str(bus), phase=phase if kind not in
                               ("power", "zero_injection") else None, element=element,
                               source=source, values=tuple(vals), sigmas=resolved, nodes=nodes))
    if problems:
        raise InvalidMeasurement(problems)
    return out


def _parse_discrete(feeder: Feeder, item: Mapping[str, Any], mid: str, kind: str,
                    where: str, problems: list[str]) -> Measurement | None:
    """A tap position, capacitor state or switch state, checked against the feeder."""
    ename = item.get("element")
    hit = feeder.state_index.get(ename.lower()) if isinstance(ename, str) else None
    want = _STATE_KIND[kind]
    if hit is None or hit[0] != want:
        what = {"tap": "regulator", "capacitor": "capacitor", "switch": "switch"}[want]
        problems.append(f"{where}: unknown {what} {ename!r}")
        return None
    k = hit[1]
    key = CHANNELS[kind][0]
    v = item.get(key)
    if kind == "switch_state":
        ok = isinstance(v, bool) or (_is_number(v) and v in (0, 1))
        if not ok:
            problems.append(f"{where}: {key!r} must be true or false, got {v!r}")
            return None
        sw = feeder.switches[k]
        return Measurement(id=mid, kind=kind, bus=sw.bus1, phase=None, element=sw.name,
                           source=None, values=(float(bool(v)),), sigmas=())
    if kind == "capacitor_state" and isinstance(v, bool):
        v = feeder.capacitors[k].num_steps if v else 0
    if not _is_number(v) or not math.isfinite(v) or v != int(v):
        problems.append(f"{where}: {key!r} must be a whole number, got {v!r}")
        return None
    if kind == "tap_position":
        r = feeder.regulators[k]
        lo, hi = r.tap_range
        if not lo <= v <= hi:
            problems.append(f"{where}: tap {int(v)} outside {r.name}'s range {lo}..{hi}")
            return None
        return Measurement(id=mid, kind=kind, bus=r.bus, phase=None, element=r.name,
                           source=None, values=(float(v),), sigmas=())
    c = feeder.capacitors[k]
    if not 0 <= v <= c.num_steps:
        problems.append(f"{where}: {int(v)} closed steps outside {c.name}'s 0..{c.num_steps}")
        return None
    return Measurement(id=mid, kind=kind, bus=c.bus, phase=None, element=c.name, source=None,
                       values=(float(v),), sigmas=(), nodes=c.nodes)


def feeder_state(feeder: Feeder, measurements: Sequence[Any]) -> FeederState:
    """The feeder state a snapshot reports: its discrete measurements over the default.

    Raises:
        InvalidMeasurement: a value that is not a whole number in its element's range
            (columnar rows reach here unchecked; parsed snapshots are checked already).
    """
    if not (feeder.regulators or feeder.capacitors or feeder.switches):
        return feeder.default_state
    changes: dict[str, int | bool] = {}
    problems: list[str] = []
    for m in measurements:
        if m.kind in DISCRETE_KINDS and getattr(m, "values", None):  # a plan has no values
            v = m.values[0]
            if not math.isfinite(v) or v != round(v):
                problems.append(f"measurement {m.id!r}: {CHANNELS[m.kind][0]!r} must be a "
                                f"whole number, got {v!r}")
                continue
            changes[m.element] = bool(v) if m.kind == "switch_state" else round(v)
    if problems:
        raise InvalidMeasurement(problems)
    try:
        return feeder.state_with(changes) if changes else feeder.default_state
    except FeederError as exc:
        raise InvalidMeasurement([str(exc)]) from exc


def default_sigma_rules(kind: str, planned: PlannedMeasurement | None,
                        scenario: Scenario) -> tuple[tuple[float, float], ...]:
    """How a missing sigma is made, per sigma key of ``kind`` (:data:`SIGMA_KEYS` order).

    Each is ``(scale, floor)``: the sigma is ``max(|value| * scale, floor)`` of the
    channel's measured value where ``scale`` is non-zero, else ``floor`` itself (angles,
    zero injections). The accuracies are the planned measurement's where ``planned`` is
    one of this kind, else the scenario's for the kind.
    """
    k = scenario.sigma_per_max_error
    if kind == "zero_injection":
        return ((0.0, scenario.zero_injection / k),)
    if planned is not None and planned.kind == kind:
        rel, ang = planned.rel_sigma, planned.angle_sigma_deg
    elif kind == "voltage_phasor":
        rel = scenario.pmu_voltage.magnitude / k
        ang = math.degrees(scenario.pmu_voltage.angle_rad / k)
    elif kind == "current_phasor":
        rel = scenario.pmu_current.magnitude / k
        ang = math.degrees(scenario.pmu_current.angle_rad / k)
    elif kind == "voltage_magnitude":
        rel, ang = scenario.voltage_magnitude / k, 0.0
    else:
        rel, ang = scenario.pseudo / k, 0.0
    if kind == "power":
        return ((rel, _MIN_SIGMA_KW), (rel, _MIN_SIGMA_KW))
    floor = _MIN_SIGMA_A if kind == "current_phasor" else 1e-9
    return ((rel, floor), (0.0, ang))[:len(SIGMA_KEYS[kind])]


def _default_sigmas(kind: str, vals: Sequence[float], given: Sequence[float | None],
                    planned: PlannedMeasurement | None, sc: Scenario) -> tuple[float, ...]:
    rules = default_sigma_rules(kind, planned, sc)
    out: list[float] = []
    for i, g in enumerate(given):
        if g is not None:
            out.append(g)
            continue
        scale, floor = rules[i]
        out.append(max(abs(vals[i]) * scale, floor) if scale else floor)
    return tuple(out)


def truth_json(feeder: Feeder, voltages_pu: Iterable[complex]) -> dict[str, Any]:
    """The ``truth`` object of a snapshot: every node's magnitude and angle."""
    v = np.asarray(list(voltages_pu))
    return {"voltages": [
        {"bus": b, "phase": p, "vm_pu": _round(float(abs(x))),
         "va_deg": _round(float(np.degrees(np.angle(x))))}
        for b, p, x in zip(feeder.node_bus, feeder.node_phase, v, strict=True)]}
