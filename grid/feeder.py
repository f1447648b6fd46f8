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
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from grid.errors import FeederError

FORMAT = "dsse-feeder/1"
PHASES = ("a", "b", "c")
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

    @property
    def nodes(self) -> tuple[int, ...]:
        """Every node of the branch, terminal 1 first."""
        return self.nodes1 + self.nodes2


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

    @property
    def v_base_v(self) -> float:
        """Voltage across each of the load's elements at which it draws its nominal power."""
        if len(self.nodes) >= 3 and self.conn == "wye":
            return self.kv * 1000.0 / np.sqrt(3.0)
        return self.kv * 1000.0

    @property
    def terminals(self) -> list[tuple[int, int | None]]:
        """The load's elements as (node, other node or None for ground).

        A wye load of n phases has n elements to ground; a single-phase delta load one
        element between its two nodes; a three-phase delta load three.
        """
        if self.conn == "wye":
            return [(n, None) for n in self.nodes]
        if len(self.nodes) == 2:
            return [(self.nodes[0], self.nodes[1])]
        k = len(self.nodes)
        return [(self.nodes[i], self.nodes[(i + 1) % k]) for i in range(k)]


@dataclass(frozen=True)
class Pmu:
    """A phasor measurement unit: the voltage at its bus and the currents of its branches."""

    bus: str
    branches: tuple[str, ...]


class Feeder:
    """A radial feeder read from ``feeder.json``.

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
            )
            for ld in data["loads"]
        ]
        self.load_by_name: dict[str, Load] = {ld.name.lower(): ld for ld in self.loads}
        self.zero_injection_buses: list[str] = list(data["zero_injection_buses"])
        self.pmus: list[Pmu] = [
            Pmu(bus=p["bus"], branches=tuple(p["branches"])) for p in data.get("pmus", [])
        ]
        self.coordinates: dict[str, tuple[float, float]] = {
            b["name"]: (float(b["x"]), float(b["y"])) for b in self.buses if "x" in b
        }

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
    def ybus_s(self) -> sp.csr_matrix:
        """Network admittance matrix in siemens (loads and source excluded)."""
        y = self.data["ybus"]
        n = self.n_nodes
        vals = np.asarray(y["g_s"], dtype=float) + 1j * np.asarray(y["b_s"], dtype=float)
        return sp.csr_matrix((vals, (y["row"], y["col"])), shape=(n, n))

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

    def bus_edges(self) -> list[tuple[str, str, str]]:
        """Edges of the bus graph as (bus1, bus2, branch name)."""
        return [(b.bus1, b.bus2, b.name) for b in self.branches]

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
    if data.get("format") != FORMAT:
        problems.append(f"format is {data.get('format')!r}, expected {FORMAT!r}")
    for key in ("name", "nodes", "node_base_kv", "buses", "ybus", "branches", "loads",
                "zero_injection_buses", "source_bus"):
        if key not in data:
            problems.append(f"missing key {key!r}")
    if not problems and len(data["nodes"]) != len(data["node_base_kv"]):
        problems.append("nodes and node_base_kv differ in length")
    return problems
