"""The feeder model every estimator and the service read: ``feeder.json``.

``feeder.json`` is written once by ``dsse import-feeder`` (through OpenDSS) and holds all
the physics an estimator needs: the bus-phase nodes in a fixed order, their base
voltages, the network admittance matrix (lines, transformers and capacitors; loads and
the source excluded), every branch with its primitive admittance, the loads, the
zero-injection buses, the source bus and the PMU buses. Nothing at serving time needs
OpenDSS.
"""

from __future__ import annotations

import hashlib
import json
import threading
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from grid.errors import FeederError

FORMAT = "dsse-feeder/1"
FORMAT_V2 = "dsse-feeder/2"
FORMATS = (FORMAT, FORMAT_V2)
PHASES = ("a", "b", "c")
_STATE_CACHE = 64  # admittance matrices kept per feeder, one per discrete state
S_BASE_VA = 1.0e6  # per-unit power base used by the estimators


@dataclass(frozen=True)
class Branch:
    """A series element between two buses (line or transformer).

    Attributes:
        name: OpenDSS element name, ``Class.name``.
        kind: ``line`` or ``transformer``.
        bus1: from-bus (terminal 1).
        bus2: to-bus (terminal 2).
        nodes1: node indices of terminal 1's conductors (ground conductors dropped).
        nodes2: node indices of terminal 2's conductors.
        yprim_s: primitive admittance in siemens over ``nodes1 + nodes2``.
    """

    name: str
    kind: str
    bus1: str
    bus2: str
    nodes1: tuple[int, ...]
    nodes2: tuple[int, ...]
    yprim_s: np.ndarray = field(repr=False, compare=False)
    length_km: float = 0.0
    bus3: str | None = None
    tap_scaled: np.ndarray | None = field(default=None, repr=False, compare=False)
    tap_shunt_s: np.ndarray | None = field(default=None, repr=False, compare=False)

    @property
    def nodes(self) -> tuple[int, ...]:
        """Every node of the branch, terminal 1 first."""
        return self.nodes1 + self.nodes2

    @property
    def buses(self) -> tuple[str, ...]:
        """The distinct buses the branch joins."""
        return (self.bus1, self.bus2) + ((self.bus3,) if self.bus3 else ())

    def yprim_at_tap(self, tap_pu: float) -> np.ndarray:
        """Primitive admittance (S) at a tap of the regulated winding (1.0: neutral).

        ``Yprim(tap) = D (Y1 - S) D + S`` with ``D`` = 1/tap on the winding's conductors,
        as OpenDSS scales a winding's coupling (``S``: its anti-float shunt, unscaled).
        """
        if self.tap_scaled is None or self.tap_shunt_s is None:
            return self.yprim_s
        d = np.where(self.tap_scaled, 1.0 / tap_pu, 1.0)
        s = np.diag(self.tap_shunt_s)
        return d[:, None] * (self.yprim_s - s) * d[None, :] + s


@dataclass(frozen=True)
class Shunt:
    """A shunt element (capacitor), part of the admittance matrix."""

    name: str
    bus: str
    nodes: tuple[int, ...]
    kvar: float


@dataclass(frozen=True)
class Load:
    """A load: its connection and nominal power.

    Attributes:
        name: OpenDSS load name (without ``Load.``).
        bus: the bus it is connected to.
        nodes: node indices; for ``delta`` loads of one phase these are the two nodes
            it sits between, for three-phase delta loads the pairs are (0,1), (1,2), (2,0).
        conn: ``wye`` or ``delta``.
        kw: nominal active power (kW, consumption positive).
        kvar: nominal reactive power (kvar).
        kv: rated voltage (kV) as OpenDSS gives it.
        model: OpenDSS load model number (1 constant PQ, 2 constant Z, 5 constant |I|).
        vminpu: below this voltage a constant-PQ load behaves as constant Z.
        vmaxpu: above this voltage a constant-PQ load behaves as constant Z.
        cvr_watts: model 4 (CVR): the exponent of ``|V|`` in its active power
            (OpenDSS's ``CVRwatts``, default 1).
        cvr_vars: model 4 (CVR): the exponent of ``|V|`` in its reactive power
            (``CVRvars``, default 2).
    """

    name: str
    bus: str
    nodes: tuple[int, ...]
    conn: str
    kw: float
    kvar: float
    kv: float
    model: int
    vminpu: float = 0.95
    vmaxpu: float = 1.05
    cvr_watts: float = 1.0
    cvr_vars: float = 2.0
    kind: str = "load"
    elements: tuple[tuple[int, int | None], ...] | None = None
    base_v: float | None = None

    @property
    def v_base_v(self) -> float:
        """Voltage across each of the load's elements at which it draws its nominal power."""
        if self.base_v is not None:
            return self.base_v
        if len(self.nodes) >= 3 and self.conn == "wye":
            return self.kv * 1000.0 / np.sqrt(3.0)
        return self.kv * 1000.0

    @property
    def is_der(self) -> bool:
        """A PV system, generator or storage element (generation negative)."""
        return self.kind != "load"

    @property
    def terminals(self) -> list[tuple[int, int | None]]:
        """The load's elements as (node, other node or None for ground).

        As OpenDSS connects them (``elements`` of feeder.json): a wye element between a
        phase conductor and the neutral conductor (ground, or a node such as the other
        half of a split-phase service), a delta element between two conductors (a
        single-phase delta load given one node sits between it and ground). Older
        documents: a wye load of n phases has n elements to ground; a single-phase delta
        load one element between its two nodes; a three-phase delta load three.
        """
        if self.elements is not None:
            return list(self.elements)
        if self.conn == "wye":
            return [(n, None) for n in self.nodes]
        if len(self.nodes) == 2:
            return [(self.nodes[0], self.nodes[1])]
        k = len(self.nodes)
        return [(self.nodes[i], self.nodes[(i + 1) % k]) for i in range(k)]


@dataclass(frozen=True)
class Regulator:
    """A regulated transformer winding: a tap changer whose position is state.

    Attributes:
        name: the controlling element (``RegControl.x``), as SCADA names the regulator.
        transformer: the transformer element (``Transformer.x``, a branch).
        winding: the tapped winding (1-based).
        bus: the bus of the tapped winding.
        tap_min_pu, tap_max_pu: tap range (p.u. turns ratio).
        num_taps: steps over the range.
        tap_step_pu: p.u. per step.
        tap: position at import, in steps from neutral.
    """

    name: str
    transformer: str
    winding: int
    bus: str
    tap_min_pu: float
    tap_max_pu: float
    num_taps: int
    tap_step_pu: float
    tap: int

    @property
    def tap_range(self) -> tuple[int, int]:
        """Lowest and highest position in steps from neutral."""
        return (round((self.tap_min_pu - 1.0) / self.tap_step_pu),
                round((self.tap_max_pu - 1.0) / self.tap_step_pu))

    def tap_pu(self, steps: int) -> float:
        """Turns ratio of a position."""
        return 1.0 + steps * self.tap_step_pu


@dataclass(frozen=True)
class Capacitor:
    """A capacitor bank whose closed steps are state."""

    name: str
    bus: str
    nodes: tuple[int, ...]
    kvar: float
    num_steps: int = 1
    controlled: bool = False
    closed_steps: int = 1


@dataclass(frozen=True)
class Switch:
    """A switch (a line flagged ``switch=yes``) whose position is state."""

    name: str
    bus1: str
    bus2: str
    normally_open: bool = False


@dataclass(frozen=True)
class FeederState:
    """The discrete state of a feeder: what the admittance matrix depends on.

    Attributes:
        taps: each regulator's position, steps from neutral (``Feeder.regulators`` order).
        capacitors: each capacitor's closed steps (``Feeder.capacitors`` order).
        switches: each switch closed or not (``Feeder.switches`` order).
    """

    taps: tuple[int, ...] = ()
    capacitors: tuple[int, ...] = ()
    switches: tuple[bool, ...] = ()


@dataclass(frozen=True)
class Pmu:
    """A phasor measurement unit: the voltage at its bus and the currents of its branches."""

    bus: str
    branches: tuple[str, ...]


class Feeder:
    """A feeder read from ``feeder.json`` (radial or meshed).

    Attributes:
        name: feeder name.
        nodes: ``bus.phase`` names in the fixed order used everywhere.
        node_base_kv: line-to-neutral base voltage of each node (kV).
        source_bus: the substation (slack) bus.
        branches: series elements.
        shunts: capacitors.
        loads: loads.
        zero_injection_buses: buses with no load and no source.
        pmus: PMUs.
        coordinates: bus coordinates (x, y) where the source gave them.
        data: the raw JSON document.
    """

    def __init__(self, data: dict[str, Any], path: Path | None = None) -> None:
        problems = _check_document(data)
        if problems:
            where = f"{path}: " if path else ""
            raise FeederError(where + "; ".join(problems))
        self.data = data
        self.path = path
        self.name: str = data["name"]
        self.nodes: list[str] = list(data["nodes"])
        self.node_index: dict[str, int] = {n: i for i, n in enumerate(self.nodes)}
        self.node_base_kv = np.asarray(data["node_base_kv"], dtype=float)
        self.source_bus: str = data["source_bus"]
        self.frequency_hz: float = float(data.get("frequency_hz", 60.0))
        self.buses: list[dict[str, Any]] = data["buses"]
        self.bus_names: list[str] = [b["name"] for b in self.buses]
        self.branches: list[Branch] = [
            Branch(
                name=b["name"],
                kind=b["kind"],
                bus1=b["bus1"],
                bus2=b["bus2"],
                nodes1=tuple(b["nodes1"]),
                nodes2=tuple(b["nodes2"]),
                yprim_s=np.asarray(b["yprim_g"], dtype=float) + 1j * np.asarray(b["yprim_b"]),
                length_km=float(b.get("length_km", 0.0)),
                bus3=b.get("bus3"),
                tap_scaled=np.asarray(b["tap_conductors"], dtype=bool)
                if "tap_conductors" in b else None,
                tap_shunt_s=np.asarray(b["tap_shunt_g"], dtype=float)
                + 1j * np.asarray(b["tap_shunt_b"], dtype=float)
                if "tap_shunt_g" in b else None,
            )
            for b in data["branches"]
        ]
        self.branch_by_name: dict[str, Branch] = {b.name.lower(): b for b in self.branches}
        self.shunts: list[Shunt] = [
            Shunt(name=s["name"], bus=s["bus"], nodes=tuple(s["nodes"]), kvar=float(s["kvar"]))
            for s in data.get("shunts", [])
        ]
        self.loads: list[Load] = [
            Load(
                name=ld["name"],
                bus=ld["bus"],
                nodes=tuple(ld["nodes"]),
                conn=ld["conn"],
                kw=float(ld["kw"]),
                kvar=float(ld["kvar"]),
                kv=float(ld["kv"]),
                model=int(ld.get("model", 1)),
                vminpu=float(ld.get("vminpu", 0.95)),
                vmaxpu=float(ld.get("vmaxpu", 1.05)),
                cvr_watts=float(ld.get("cvr_watts", 1.0)),
                cvr_vars=float(ld.get("cvr_vars", 2.0)),
                kind=str(ld.get("kind", "load")),
                elements=tuple((int(a), None if int(b) < 0 else int(b))
                               for a, b in ld["elements"]) if "elements" in ld else None,
                base_v=float(ld["v_base_v"]) if "v_base_v" in ld else None,
            )
            for ld in data["loads"]
        ]
        self.load_by_name: dict[str, Load] = {ld.name.lower(): ld for ld in self.loads}
        # the position in ``loads`` of the load ``load_by_name`` gives for a name
        self.load_index: dict[str, int] = {ld.name.lower(): i for i, ld in enumerate(self.loads)}
        self.load_buses: frozenset[str] = frozenset(ld.bus for ld in self.loads)
        self.zero_injection_buses: list[str] = list(data["zero_injection_buses"])
        self.pmus: list[Pmu] = [
            Pmu(bus=p["bus"], branches=tuple(p["branches"])) for p in data.get("pmus", [])
        ]
        self.coordinates: dict[str, tuple[float, float]] = {
            b["name"]: (float(b["x"]), float(b["y"])) for b in self.buses if "x" in b
        }
        self.regulators: list[Regulator] = [
            Regulator(name=r["name"], transformer=r["transformer"], winding=int(r["winding"]),
                      bus=r["bus"], tap_min_pu=float(r["tap_min_pu"]),
                      tap_max_pu=float(r["tap_max_pu"]), num_taps=int(r["num_taps"]),
                      tap_step_pu=float(r["tap_step_pu"]), tap=int(r["tap"]))
            for r in data.get("regulators", [])
        ]
        self.capacitors: list[Capacitor] = [
            Capacitor(name=c["name"], bus=c["bus"], nodes=tuple(c["nodes"]),
                      kvar=float(c["kvar"]), num_steps=int(c.get("num_steps", 1)),
                      controlled=bool(c.get("controlled", False)),
                      closed_steps=int(c.get("closed_steps", 1)))
            for c in data.get("capacitors", [])
        ]
        self.switches: list[Switch] = [
            Switch(name=s["name"], bus1=s["bus1"], bus2=s["bus2"],
                   normally_open=bool(s.get("normally_open", False)))
            for s in data.get("switches", [])
        ]
        self.state_index: dict[str, tuple[str, int]] = {}
        for kind, items in (("tap", self.regulators), ("capacitor", self.capacitors),
                            ("switch", self.switches)):
            for k, it in enumerate(items):
                self.state_index[it.name.lower()] = (kind, k)
                self.state_index[it.name.lower().split(".", 1)[-1]] = (kind, k)
        for k, r in enumerate(self.regulators):  # a tap may be named by its transformer too
            self.state_index.setdefault(r.transformer.lower(), ("tap", k))
        self._state_lock = threading.Lock()
        self._y_cache: OrderedDict[FeederState, sp.csr_matrix] = OrderedDict()

    @classmethod
    def load(cls, path: str | Path) -> Feeder:
        """Read a feeder from ``feeder.json`` or a folder that holds one.

        Raises:
            FeederError: the file is missing, is not JSON, or is not a feeder document.
        """
        p = Path(path)
        if p.is_dir():
            p = p / "feeder.json"
        if not p.is_file():
            raise FeederError(f"no feeder file at {p}")
        try:
            data = json.loads(p.read_text())
        except json.JSONDecodeError as exc:
            raise FeederError(f"{p} is not valid JSON: {exc}") from exc
        if not isinstance(data, dict):
            raise FeederError(f"{p} does not hold a JSON object")
        return cls(data, path=p)

    def same_network(self, other: Feeder, rtol: float = 1e-9) -> bool:
        """Whether two documents describe the same network, whatever their format.

        Same nodes and bases, loads (names, elements, ratings), PMUs and state elements,
        and admittance matrices equal to ``rtol`` of their largest entry.
        """
        def loads(f: Feeder) -> list[tuple[Any, ...]]:
            return [(ld.name, tuple(ld.terminals), ld.kw, ld.kvar, ld.model, ld.kind,
                     round(ld.v_base_v, 6), ld.cvr_watts, ld.cvr_vars) for ld in f.loads]

        if (self.nodes != other.nodes or loads(self) != loads(other)
                or self.source_bus != other.source_bus
                or [(p.bus, p.branches) for p in self.pmus]
                != [(p.bus, p.branches) for p in other.pmus]
                or not np.allclose(self.node_base_kv, other.node_base_kv, rtol=1e-12)):
            return False
        a, b = self.ybus_s, other.ybus_s
        return bool(abs(a - b).max() <= rtol * abs(a).max())

    @property
    def n_nodes(self) -> int:
        """Number of bus-phase nodes."""
        return len(self.nodes)

    @cached_property
    def sha256(self) -> str:
        """Content hash of the feeder document (stable key order)."""
        blob = json.dumps(self.data, sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()

    @cached_property
    def ybus_fixed_s(self) -> sp.csr_matrix:
        """The admittance of every element that is not state (siemens)."""
        y = self.data["ybus"]
        n = self.n_nodes
        vals = np.asarray(y["g_s"], dtype=float) + 1j * np.asarray(y["b_s"], dtype=float)
        return sp.csr_matrix((vals, (y["row"], y["col"])), shape=(n, n))

    @cached_property
    def _state_branches(self) -> dict[str, Any]:
        tapped = {r.transformer.lower(): k for k, r in enumerate(self.regulators)}
        switched = {s.name.lower(): k for k, s in enumerate(self.switches)}
        out: dict[str, Any] = {"tap": [], "switch": [], "capacitor": []}
        if self.data.get("ybus", {}).get("part") != "fixed":
            return out
        for br in self.branches:
            if br.name.lower() in tapped:
                out["tap"].append((tapped[br.name.lower()], br))
            elif br.kind == "switch" and br.name.lower() in switched:
                out["switch"].append((switched[br.name.lower()], br))
        caps = {c.name.lower(): k for k, c in enumerate(self.capacitors)}
        for sh in self.data.get("shunts", []):
            if sh.get("state_element") == "capacitor" and sh["name"].lower() in caps:
                y = np.asarray(sh["yprim_g"], dtype=float) + 1j * np.asarray(sh["yprim_b"])
                out["capacitor"].append((caps[sh["name"].lower()], tuple(sh["conductors"]), y))
        return out

    @cached_property
    def default_state(self) -> FeederState:
        """The state the feeder was imported in (taps, capacitors and switches as found)."""
        return FeederState(taps=tuple(r.tap for r in self.regulators),
                           capacitors=tuple(c.closed_steps for c in self.capacitors),
                           switches=tuple(not s.normally_open for s in self.switches))

    def ybus_s_at(self, state: FeederState | None = None) -> sp.csr_matrix:
        """Admittance matrix in siemens at a discrete state (the default state if None).

        The fixed part is stored once; a state adds its regulators' admittances at their
        taps, its closed capacitors and its closed switches (a few small stamps). The
        result is kept for the latest states, so a snapshot in a known state costs a
        dictionary look-up and a tap change one sparse sum of the fixed part and stamps.
        """
        st = self.check_state(state or self.default_state)
        with self._state_lock:
            y = self._y_cache.get(st)
            if y is not None:
                self._y_cache.move_to_end(st)
                return y
        rows: list[np.ndarray] = []
        cols: list[np.ndarray] = []
        vals: list[np.ndarray] = []

        def add(conds: Sequence[int], yp: np.ndarray) -> None:
            c = np.asarray(conds, dtype=int)
            rows.append(np.repeat(c, len(c)))
            cols.append(np.tile(c, len(c)))
            vals.append(yp.ravel())

        parts = self._state_branches
        for k, br in parts["tap"]:
            add(br.nodes, br.yprim_at_tap(self.regulators[k].tap_pu(st.taps[k])))
        for k, br in parts["switch"]:
            if st.switches[k]:
                add(br.nodes, br.yprim_s)
        for k, conds, yp in parts["capacitor"]:
            cap = self.capacitors[k]
            if st.capacitors[k]:
                add(conds, yp * (st.capacitors[k] / max(cap.num_steps, 1)))
        y = self.ybus_fixed_s
        if vals:
            n = self.n_nodes
            extra = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows),
                                                          np.concatenate(cols))), shape=(n, n))
            y = (y + extra).tocsr()
        with self._state_lock:
            self._y_cache[st] = y
            while len(self._y_cache) > _STATE_CACHE:
                self._y_cache.popitem(last=False)
        return y

    def ybus_pu_at(self, state: FeederState | None = None) -> sp.csr_matrix:
        """Admittance matrix in per unit of each node's base at a state."""
        return (sp.diags(1.0 / self.i_base_a) @ self.ybus_s_at(state)
                @ sp.diags(self.v_base_v)).tocsr()

    def branch_yprim_s(self, branch: Branch, state: FeederState | None = None) -> np.ndarray:
        """A branch's primitive admittance at a state (zero for an open switch)."""
        st = state or self.default_state
        for k, br in self._state_branches["tap"]:
            if br is branch:
                return br.yprim_at_tap(self.regulators[k].tap_pu(st.taps[k]))
        for k, br in self._state_branches["switch"]:
            if br is branch and not st.switches[k]:
                return np.zeros_like(br.yprim_s)
        return branch.yprim_s

    def check_state(self, state: FeederState) -> FeederState:
        """The state itself, if it fits the feeder.

        Raises:
            FeederError: wrong lengths, a tap outside its range or a capacitor step count
                outside 0..num_steps (every problem named).
        """
        problems: list[str] = []
        if len(state.taps) != len(self.regulators):
            problems.append(f"{len(state.taps)} tap positions for {len(self.regulators)} "
                            "regulators")
        else:
            for r, t in zip(self.regulators, state.taps, strict=True):
                lo, hi = r.tap_range
                if not lo <= t <= hi:
                    problems.append(f"{r.name}: tap {t} outside {lo}..{hi}")
        if len(state.capacitors) != len(self.capacitors):
            problems.append(f"{len(state.capacitors)} capacitor states for "
                            f"{len(self.capacitors)} capacitors")
        else:
            for c, s in zip(self.capacitors, state.capacitors, strict=True):
                if not 0 <= s <= c.num_steps:
                    problems.append(f"{c.name}: {s} closed steps outside 0..{c.num_steps}")
        if len(state.switches) != len(self.switches):
            problems.append(f"{len(state.switches)} switch states for {len(self.switches)} "
                            "switches")
        if problems:
            raise FeederError("; ".join(problems))
        return state

    def state_with(self, changes: Mapping[str, int | bool],
                   base: FeederState | None = None) -> FeederState:
        """A state with some elements changed: ``{name: tap steps | closed steps | closed}``.

        Names are the regulator (or its transformer), capacitor or switch names, with or
        without the class prefix, case-insensitive.

        Raises:
            FeederError: an unknown name or a value outside its range.
        """
        st = base or self.default_state
        taps, caps, sws = list(st.taps), list(st.capacitors), list(st.switches)
        problems: list[str] = []
        for name, value in changes.items():
            hit = self.state_index.get(str(name).lower())
            if hit is None:
                problems.append(f"no regulator, capacitor or switch named {name!r}")
                continue
            kind, k = hit
            if kind == "tap":
                taps[k] = int(value)
            elif kind == "capacitor":
                caps[k] = int(value)
            else:
                sws[k] = bool(value)
        if problems:
            raise FeederError("; ".join(problems))
        return self.check_state(FeederState(tuple(taps), tuple(caps), tuple(sws)))

    @cached_property
    def ybus_s(self) -> sp.csr_matrix:
        """Network admittance matrix in siemens at the default state."""
        return self.ybus_s_at(None)

    @cached_property
    def v_base_v(self) -> np.ndarray:
        """Line-to-neutral base voltage of each node in volts."""
        return self.node_base_kv * 1000.0

    @cached_property
    def i_base_a(self) -> np.ndarray:
        """Current base of each node in amperes (S_BASE_VA / v_base_v)."""
        return S_BASE_VA / self.v_base_v

    @cached_property
    def ybus_pu(self) -> sp.csr_matrix:
        """Admittance matrix in per unit of each node's own base: ``I_pu = Y_pu V_pu``."""
        return (sp.diags(1.0 / self.i_base_a) @ self.ybus_s @ sp.diags(self.v_base_v)).tocsr()

    @cached_property
    def node_bus(self) -> list[str]:
        """Bus name of each node."""
        return [n.rsplit(".", 1)[0] for n in self.nodes]

    @cached_property
    def node_phase(self) -> list[str]:
        """Phase letter of each node."""
        return [n.rsplit(".", 1)[1] for n in self.nodes]

    @cached_property
    def bus_nodes(self) -> dict[str, list[int]]:
        """Node indices of every bus, phases in a, b, c order."""
        out: dict[str, list[int]] = {b: [] for b in self.bus_names}
        for i, b in enumerate(self.node_bus):
            out[b].append(i)
        return out

    @cached_property
    def source_nodes(self) -> list[int]:
        """Node indices of the source bus."""
        return self.bus_nodes[self.source_bus]

    def node(self, bus: str, phase: str) -> int:
        """Index of node ``bus.phase``.

        Raises:
            KeyError: no such node.
        """
        return self.node_index[f"{bus}.{phase}"]

    def bus_edges(self, state: FeederState | None = None) -> list[tuple[str, str, str]]:
        """Edges of the bus graph as (bus1, bus2, branch name), open switches left out.

        Several branches between the same buses (a bank of single-phase units) give
        several entries; a three-winding transformer joining three buses gives two.
        """
        st = state or self.default_state
        open_names = {s.name.lower() for s, closed in zip(self.switches, st.switches,
                                                            strict=True) if not closed}
        out = []
        for b in self.branches:
            if b.name.lower() in open_names:
                continue
            out.append((b.bus1, b.bus2, b.name))
            if b.bus3:
                out.append((b.bus1, b.bus3, b.name))
        return out

    def branch(self, name: str) -> Branch:
        """Branch by name, case-insensitive, with or without the class prefix.

        Raises:
            KeyError: no such branch.
        """
        key = name.lower()
        if key in self.branch_by_name:
            return self.branch_by_name[key]
        for b in self.branches:
            if b.name.lower().split(".", 1)[1] == key:
                return b
        raise KeyError(name)


def _check_document(data: dict[str, Any]) -> list[str]:
    problems: list[str] = []
    if data.get("format") not in FORMATS:
        problems.append(f"format is {data.get('format')!r}, expected one of "
                        f"{', '.join(FORMATS)}")
    for key in ("name", "nodes", "node_base_kv", "buses", "ybus", "branches", "loads",
                "zero_injection_buses", "source_bus"):
        if key not in data:
            problems.append(f"missing key {key!r}")
    if not problems and len(data["nodes"]) != len(data["node_base_kv"]):
        problems.append("nodes and node_base_kv differ in length")
    return problems
