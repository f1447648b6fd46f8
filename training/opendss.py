"""OpenDSS through OpenDSSDirect: compile a feeder, import it to ``feeder.json``, solve.

This is the only module that talks to OpenDSS. The import reads every power-delivery
element's primitive admittance and assembles the network admittance matrix from them
(loads and source excluded), so that ``Y V = I`` holds with ``I`` the load and source
injections of a solved point.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import networkx as nx
import numpy as np

from grid.errors import FeederCompileError, FeederError
from grid.feeder import FORMAT, PHASES, Feeder

_INCLUDE = re.compile(r"^\s*(redirect|compile|buscoords|set\s+buscoords\s*=)\s*\(?\s*([^\s)!]+)",
                      re.IGNORECASE)
_NEW = re.compile(r"^\s*new\s+(?:object\s*=\s*)?([a-z]+)\.([^\s]+)", re.IGNORECASE)


def _dss() -> Any:
    import opendssdirect as dss

    return dss


def _command(cmd: str) -> None:
    dss = _dss()
    try:
        dss.Text.Command(cmd)
    except Exception as exc:  # OpenDSSDirect raises its own DSSException
        raise FeederCompileError(f"OpenDSS rejected '{cmd}': {exc}") from exc


def source_files(dss_file: Path) -> dict[str, str]:
    """The DSS entry file and every file it redirects to, as {relative path: text}.

    Raises:
        FeederError: a referenced file does not exist.
    """
    root = dss_file.parent
    out: dict[str, str] = {}

    def visit(path: Path) -> None:
        rel = path.relative_to(root).as_posix() if path.is_relative_to(root) else path.name
        if rel in out:
            return
        if not path.is_file():
            raise FeederError(f"{dss_file}: referenced file {path} does not exist")
        text = path.read_text(errors="replace")
        out[rel] = text
        for line in text.splitlines():
            m = _INCLUDE.match(line.split("!")[0].split("//")[0])
            if m:
                visit((path.parent / m.group(2)).resolve())

    visit(dss_file.resolve())
    return out


def compile_feeder(dss_file: str | Path) -> None:
    """Compile a DSS file into the OpenDSS engine and solve its base case.

    Raises:
        FeederCompileError: the file is missing, does not compile, or does not solve.
    """
    path = Path(dss_file).resolve()
    if not path.is_file():
        raise FeederCompileError(f"no such DSS file: {path}")
    dss = _dss()
    cwd = os.getcwd()
    dss.Text.Command("Clear")
    try:
        _command(f"Compile [{path}]")
    finally:
        os.chdir(cwd)  # OpenDSS's Compile changes the working directory
    if not dss.Circuit.Name():
        raise FeederCompileError(f"{path} defines no circuit")
    dss.Text.Command("Set ControlMode=Off")
    _command("Solve")
    if not dss.Solution.Converged():
        raise FeederCompileError(f"{path}: the base-case power flow does not converge")


def compile_sources(files: dict[str, str], entry: str, workdir: Path | None = None) -> Path:
    """Write embedded DSS sources to a folder and compile them; returns the entry path."""
    base = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="dsse-feeder-"))
    for rel, text in files.items():
        p = base / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    compile_feeder(base / entry)
    return base / entry


def _phase_of(node_number: int, where: str) -> str:
    if 1 <= node_number <= 3:
        return PHASES[node_number - 1]
    raise FeederError(
        f"{where}: conductor on node {node_number}; only phase nodes 1-3 and ground are modelled"
    )


def _original_names(files: dict[str, str]) -> dict[str, str]:
    names: dict[str, str] = {}
    for text in files.values():
        for line in text.splitlines():
            m = _NEW.match(line)
            if m:
                key = f"{m.group(1)}.{m.group(2)}"
                names[key.lower()] = f"{m.group(1).capitalize()}.{m.group(2)}"
    return names


def _element_nodes(node_index: dict[str, int], where: str) -> tuple[list[int | None], list[str]]:
    """Global node index of each conductor of the active element (None for ground)."""
    dss = _dss()
    order = dss.CktElement.NodeOrder()
    buses = [b.split(".")[0].lower() for b in dss.CktElement.BusNames()]
    ncond = dss.CktElement.NumConductors()
    out: list[int | None] = []
    for k, node in enumerate(order):
        bus = buses[k // ncond]
        if node == 0:
            out.append(None)
        else:
            out.append(node_index[f"{bus}.{_phase_of(node, where)}"])
    return out, buses


def _yprim(n: int) -> np.ndarray:
    flat = np.asarray(_dss().CktElement.YPrim(), dtype=float)
    return (flat[0::2] + 1j * flat[1::2]).reshape(n, n)


@dataclass
class _Parts:
    nodes: list[str]
    node_base_kv: list[float]
    buses: list[dict[str, Any]]


def _read_nodes() -> tuple[_Parts, dict[str, int]]:
    dss = _dss()
    ynodes = [n.lower() for n in dss.Circuit.YNodeOrder()]
    bus_order: list[str] = []
    for n in ynodes:
        b = n.split(".")[0]
        if b not in bus_order:
            bus_order.append(b)
    nodes: list[str] = []
    base: list[float] = []
    buses: list[dict[str, Any]] = []
    for b in bus_order:
        dss.Circuit.SetActiveBus(b)
        kv = dss.Bus.kVBase()
        if kv <= 0:
            raise FeederError(f"bus {b} has no base voltage; set VoltageBases and CalcVoltageBases")
        phases = []
        for num in sorted(dss.Bus.Nodes()):
            ph = _phase_of(num, f"bus {b}")
            phases.append(ph)
            nodes.append(f"{b}.{ph}")
            base.append(kv)
        entry: dict[str, Any] = {"name": b, "phases": phases,
                                 "base_kv_ll": round(kv * np.sqrt(3), 6)}
        if dss.Bus.Coorddefined():
            entry["x"], entry["y"] = float(dss.Bus.X()), float(dss.Bus.Y())
        buses.append(entry)
    index = {n: i for i, n in enumerate(nodes)}
    return _Parts(nodes, base, buses), index


def import_feeder(
    dss_file: str | Path,
    pmu_buses: Sequence[str],
    name: str | None = None,
) -> dict[str, Any]:
    """Compile a radial OpenDSS feeder and return its ``feeder.json`` document.

    Args:
        dss_file: the entry DSS file.
        pmu_buses: buses where PMUs measure the voltage and every branch current.
        name: feeder name; the circuit's name when omitted.

    Raises:
        FeederCompileError: the file does not compile or solve.
        FeederError: a PMU bus does not exist, the feeder is meshed or not connected,
            or an element cannot be modelled.
    """
    path = Path(dss_file).resolve()
    files = source_files(path) if path.is_file() else {}
    compile_feeder(path)
    dss = _dss()
    originals = _original_names(files)

    def orig(full: str) -> str:
        return originals.get(full.lower(), full)

    parts, index = _read_nodes()
    n = len(parts.nodes)
    rows: list[int] = []
    cols: list[int] = []
    vals: list[complex] = []
    branches: list[dict[str, Any]] = []
    shunts: list[dict[str, Any]] = []
    source_bus = dss.Vsources.Name() and None
    dss.Vsources.First()
    dss.Circuit.SetActiveElement(f"Vsource.{dss.Vsources.Name()}")
    source_bus = dss.CktElement.BusNames()[0].split(".")[0].lower()

    def stamp(conds: list[int | None], y: np.ndarray) -> None:
        for a, ia in enumerate(conds):
            if ia is None:
                continue
            for b, ib in enumerate(conds):
                if ib is None or y[a, b] == 0:
                    continue
                rows.append(ia)
                cols.append(ib)
                vals.append(complex(y[a, b]))

    for el in dss.PDElements.AllNames() if hasattr(dss.PDElements, "AllNames") else []:
        dss.Circuit.SetActiveElement(el)
        if not dss.CktElement.Enabled():
            continue
        cls = el.split(".")[0].lower()
        conds, buses = _element_nodes(index, el)
        y = _yprim(len(conds))
        stamp(conds, y)
        nterm = dss.CktElement.NumTerminals()
        ncond = dss.CktElement.NumConductors()
        keep = [k for k, c in enumerate(conds) if c is not None]
        if cls == "capacitor" or (nterm == 2 and all(c is None for c in conds[ncond:])):
            shunts.append({
                "name": orig(el),
                "bus": buses[0],
                "nodes": [c for c in conds[:ncond] if c is not None],
                "kvar": _capacitor_kvar(el) if cls == "capacitor" else 0.0,
            })
            continue
        if nterm != 2:
            raise FeederError(f"{el}: elements with {nterm} terminals are not supported")
        t1 = [k for k in keep if k < ncond]
        t2 = [k for k in keep if k >= ncond]
        yk = y[np.ix_(keep, keep)]
        branches.append({
            "name": orig(el),
            "kind": "transformer" if cls == "transformer" else "line",
            "bus1": buses[0],
            "bus2": buses[1],
            "phases": [parts.nodes[conds[k]].split(".")[1] for k in t1],  # type: ignore[index]
            "nodes1": [conds[k] for k in t1],
            "nodes2": [conds[k] for k in t2],
            "yprim_g": np.round(yk.real, 12).tolist(),
            "yprim_b": np.round(yk.imag, 12).tolist(),
        })

    loads = _read_loads(index, orig)
    _check_radial(parts.buses, branches, source_bus)
    load_buses = {ld["bus"] for ld in loads}
    zero_injection = [b["name"] for b in parts.buses
                      if b["name"] not in load_buses and b["name"] != source_bus]
    bus_set = {b["name"] for b in parts.buses}
    pmus = []
    missing = [p for p in pmu_buses if p.lower() not in bus_set]
    if missing:
        raise FeederError(f"PMU bus {', '.join(missing)} does not exist in {path.name}")
    for p in pmu_buses:
        b = p.lower()
        pmus.append({"bus": b, "branches": [br["name"] for br in branches
                                             if b in (br["bus1"], br["bus2"])]})
    # merge duplicate stamps
    coo: dict[tuple[int, int], complex] = {}
    for r, c, v in zip(rows, cols, vals, strict=True):
        coo[(r, c)] = coo.get((r, c), 0j) + v
    keys = sorted(coo)
    doc: dict[str, Any] = {
        "format": FORMAT,
        "name": name or dss.Circuit.Name(),
        "frequency_hz": float(dss.Solution.Frequency()),
        "source_bus": source_bus,
        "nodes": parts.nodes,
        "node_base_kv": parts.node_base_kv,
        "buses": parts.buses,
        "ybus": {
            "shape": [n, n],
            "row": [k[0] for k in keys],
            "col": [k[1] for k in keys],
            "g_s": [round(coo[k].real, 12) for k in keys],
            "b_s": [round(coo[k].imag, 12) for k in keys],
        },
        "branches": branches,
        "shunts": shunts,
        "loads": loads,
        "zero_injection_buses": zero_injection,
        "pmus": pmus,
        "opendss": {
            "entry": path.relative_to(path.parent).as_posix(),
            "files": files,
            "sha256": hashlib.sha256(
                json.dumps(files, sort_keys=True).encode()).hexdigest(),
        },
    }
    Feeder(doc)  # validates the document
    return doc


def _capacitor_kvar(element: str) -> float:
    dss = _dss()
    dss.Capacitors.Name(element.split(".", 1)[1])
    return float(dss.Capacitors.kvar())


def _read_loads(index: dict[str, int], orig: Any) -> list[dict[str, Any]]:
    dss = _dss()
    loads: list[dict[str, Any]] = []
    i = dss.Loads.First()
    while i:
        name = dss.Loads.Name()
        el = f"Load.{name}"
        dss.Circuit.SetActiveElement(el)
        if dss.CktElement.Enabled():
            conds, buses = _element_nodes(index, el)
            nodes = [c for c in conds if c is not None]
            delta = bool(dss.Loads.IsDelta())
            if delta and dss.CktElement.NumPhases() == 1 and len(nodes) != 2:
                raise FeederError(f"{el}: a single-phase delta load needs two phase nodes")
            loads.append({
                "name": orig(el).split(".", 1)[1],
                "bus": buses[0],
                "nodes": nodes[: max(2, dss.CktElement.NumPhases())] if delta else
                nodes[: dss.CktElement.NumPhases()],
                "conn": "delta" if delta else "wye",
                "kw": float(dss.Loads.kW()),
                "kvar": float(dss.Loads.kvar()),
                "kv": float(dss.Loads.kV()),
                "model": int(dss.Loads.Model()),
                "vminpu": float(dss.Loads.Vminpu()),
                "vmaxpu": float(dss.Loads.Vmaxpu()),
            })
        i = dss.Loads.Next()
    return loads


def _check_radial(buses: list[dict[str, Any]], branches: list[dict[str, Any]], source: str) -> None:
    g = nx.MultiGraph()
    g.add_nodes_from(b["name"] for b in buses)
    for br in branches:
        g.add_edge(br["bus1"], br["bus2"], name=br["name"])
    if not nx.is_connected(g):
        islands = [c for c in nx.connected_components(g) if source not in c]
        shown = ", ".join(sorted(next(iter(islands)))[:5])
        raise FeederError(f"feeder is not connected: buses {shown} are not reached from {source}")
    if g.number_of_edges() != g.number_of_nodes() - 1:
        cycle = nx.cycle_basis(nx.Graph(g)) or [[e[0], e[1]] for e in g.edges() if
                                                g.number_of_edges(e[0], e[1]) > 1]
        raise FeederError(
            f"feeder is meshed, a radial feeder is assumed: loop through buses "
            f"{', '.join(cycle[0][:8])}"
        )


def write_feeder(doc: dict[str, Any], out_dir: str | Path) -> Path:
    """Write a ``feeder.json`` document into ``out_dir``; returns the file path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    p = out / "feeder.json"
    p.write_text(json.dumps(doc, indent=1))
    return p


class PowerFlow:
    """A compiled feeder ready for repeated power flows (loads set, solve, read).

    Args:
        feeder: the feeder; its embedded OpenDSS source is compiled.
    """

    def __init__(self, feeder: Feeder) -> None:
        src = feeder.data.get("opendss") or {}
        if not src.get("files"):
            raise FeederError(f"{feeder.name}: feeder.json carries no OpenDSS source")
        self.feeder = feeder
        self._tmp = tempfile.TemporaryDirectory(prefix="dsse-pf-")
        compile_sources(src["files"], src["entry"], Path(self._tmp.name))
        dss = _dss()
        volt_order = [n.lower() for n in dss.Circuit.AllNodeNames()]
        pos = {n: i for i, n in enumerate(volt_order)}
        self._perm = np.array(
            [pos[f"{b}.{PHASES.index(p) + 1}"] for b, p in
             (n.rsplit(".", 1) for n in feeder.nodes)], dtype=int)
        self.load_names = [ld.name for ld in feeder.loads]
        names = [x.lower() for x in dss.Loads.AllNames()]
        self._load_idx = [names.index(ld.name.lower()) + 1 for ld in feeder.loads]
        self._pmu_elements: list[tuple[str, str, int]] = []
        for pmu in feeder.pmus:
            for br in pmu.branches:
                b = feeder.branch(br)
                self._pmu_elements.append((pmu.bus, b.name, 1 if b.bus1 == pmu.bus else 2))

    @property
    def pmu_currents(self) -> list[tuple[str, str, int]]:
        """The (PMU bus, branch, terminal) of each current phasor read at the PMUs."""
        return self._pmu_elements

    def set_loads(self, p_kw: Iterable[float], q_kvar: Iterable[float]) -> None:
        """Set every load's nominal kW and kvar, in the feeder's load order."""
        loads = _dss().Loads
        for idx, p, q in zip(self._load_idx, p_kw, q_kvar, strict=True):
            loads.Idx(idx)
            loads.kW(float(p))
            loads.kvar(float(q))

    def solve(self) -> None:
        """Run one power flow with controls off.

        Raises:
            FeederCompileError: the power flow does not converge.
        """
        dss = _dss()
        dss.Solution.Solve()
        if not dss.Solution.Converged():
            raise FeederCompileError(f"{self.feeder.name}: power flow did not converge")

    def voltages_v(self) -> np.ndarray:
        """Complex node voltages in volts, in the feeder's node order."""
        flat = np.asarray(_dss().Circuit.AllBusVolts(), dtype=float)
        return (flat[0::2] + 1j * flat[1::2])[self._perm]

    def load_powers(self) -> tuple[np.ndarray, np.ndarray]:
        """Every load's actual P (kW) and Q (kvar) at the solved point."""
        dss = _dss()
        p = np.empty(len(self._load_idx))
        q = np.empty(len(self._load_idx))
        for k, idx in enumerate(self._load_idx):
            dss.Loads.Idx(idx)
            s = dss.CktElement.Powers()
            p[k] = sum(s[0::2])
            q[k] = sum(s[1::2])
        return p, q

    def branch_currents_a(self) -> np.ndarray:
        """Current phasors (A) of each PMU branch at the PMU-side terminal, phases flattened.

        Positive current flows from the PMU bus into the branch.
        """
        dss = _dss()
        out: list[complex] = []
        for _bus, name, term in self._pmu_elements:
            dss.Circuit.SetActiveElement(name)
            flat = np.asarray(dss.CktElement.Currents(), dtype=float)
            c = flat[0::2] + 1j * flat[1::2]
            ncond = dss.CktElement.NumConductors()
            br = self.feeder.branch(name)
            nph = len(br.nodes1) if term == 1 else len(br.nodes2)
            start = 0 if term == 1 else ncond
            out.extend(c[start:start + nph])
        return np.asarray(out)

    def injections_a(self) -> np.ndarray:
        """Node current injections (A) from loads and source, feeder node order."""
        dss = _dss()
        pos = {n: i for i, n in enumerate(self.feeder.nodes)}
        inj = np.zeros(self.feeder.n_nodes, dtype=complex)
        for el in [f"Load.{x}" for x in dss.Loads.AllNames()] + [
                f"Vsource.{x}" for x in dss.Vsources.AllNames()]:
            dss.Circuit.SetActiveElement(el)
            flat = np.asarray(dss.CktElement.Currents(), dtype=float)
            c = flat[0::2] + 1j * flat[1::2]
            order = dss.CktElement.NodeOrder()
            buses = [b.split(".")[0].lower() for b in dss.CktElement.BusNames()]
            ncond = dss.CktElement.NumConductors()
            for k, node in enumerate(order):
                if node == 0:
                    continue
                key = f"{buses[k // ncond]}.{PHASES[node - 1]}"
                inj[pos[key]] -= c[k]
        return inj
