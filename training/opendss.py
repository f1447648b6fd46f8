"""OpenDSS through OpenDSSDirect: compile a feeder, import it to ``feeder.json``, solve.

This is the only module that talks to OpenDSS. The import reads every element as OpenDSS
connects it: each terminal's nodes in the element's own node order (never parsed from bus
strings), and each power-delivery element's primitive admittance. The network admittance
matrix is assembled from them (loads, DERs and the source excluded), so that ``Y V = I``
holds with ``I`` the load, DER and source injections of a solved point.

What can change in the field is kept as *state*, not folded into the matrix: each
regulated transformer winding (its tap range and step, and its admittance as a function
of the tap), each capacitor (closed or open) and each switch (closed or open). The fixed
part of the matrix is stored; :class:`grid.feeder.Feeder` adds the state's elements.

Element kinds: lines (switches among them), transformers of any number of windings and
connections (center-tapped split-phase units, delta/wye/open-delta banks, single-phase
units banked between the same buses), reactors and capacitors (series or shunt), loads,
PV systems, generators, storage, one voltage source. Controls and meters (RegControl,
CapControl, fuses, energy meters, ...) are known and left to OpenDSS. Any other element
kind is refused with its name.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import tempfile
from collections.abc import Iterable, Sequence
from functools import cached_property
from pathlib import Path
from typing import Any

import networkx as nx
import numpy as np

from grid.errors import FeederCompileError, FeederError
from grid.feeder import FORMAT_V2, PHASES, Feeder, FeederState

_INCLUDE = re.compile(r"^\s*(redirect|compile|buscoords|set\s+buscoords\s*=)\s*\(?\s*([^\s)!]+)",
                      re.IGNORECASE)
# files a property reads: mult=(file=x.csv), csvfile=x, sngfile=, dblfile=, ...
_FILE_PROP = re.compile(
    r"\b(?:file|csvfile|sngfile|dblfile|pqcsvfile)\s*=\s*['\"]?([^\s)'\"]+)", re.IGNORECASE)
_NEW = re.compile(r"^\s*new\s+(?:object\s*=\s*)?([a-z]+)\.([^\s]+)", re.IGNORECASE)
BRANCH_CLASSES = ("line", "transformer", "reactor", "capacitor")
INJECTION_CLASSES = {"load": "load", "pvsystem": "pv", "generator": "generator",
                     "storage": "storage"}
CONTROL_CLASSES = ("regcontrol", "capcontrol", "swtcontrol", "fuse", "recloser", "relay",
                   "energymeter", "monitor", "invcontrol", "expcontrol", "storagecontroller",
                   "gencontrol", "sensor", "loadshape", "linecode", "wiredata", "linegeometry",
                   "xfmrcode", "growthshape", "tcc_curve", "spectrum", "xycurve", "tshape",
                   "priceshape", "cndata", "tsdata", "linespacing")
# OpenDSS length-unit codes: none, mi, kft, km, m, ft, in, cm, mm
_LENGTH_KM = {0: 1.0, 1: 1.609344, 2: 0.3048, 3: 1.0, 4: 1e-3, 5: 0.3048e-3, 6: 0.0254e-3,
              7: 1e-5, 8: 1e-6}
_TAP_CHECK_TOL = 1e-12  # the tap model must reproduce OpenDSS's admittance to this (relative)


def _dss() -> Any:
    import opendssdirect as dss

    return dss


def _command(cmd: str) -> None:
    dss = _dss()
    try:
        dss.Text.Command(cmd)
    except Exception as exc:  # OpenDSSDirect raises its own DSSException
        raise FeederCompileError(f"OpenDSS rejected '{cmd}': {exc}") from exc


def _find_file(base: Path, ref: str) -> Path:
    """A referenced file, found as OpenDSS on Windows would (backslashes, any case)."""
    p = (base / ref.replace("\\", "/")).resolve()
    if p.exists() or not p.parent.is_dir():
        return p
    low = p.name.lower()
    for q in p.parent.iterdir():
        if q.name.lower() == low:
            return q
    return p


def source_files(dss_file: Path) -> dict[str, str]:
    """The DSS entry file and every file it reads, as {relative path: text}.

    Followed: ``Redirect``/``Compile``/``BusCoords`` and every file a property names
    (``mult=(file=...)``, ``csvfile=``, ...), relative to the file that names them. Paths
    are relative to the folder that holds them all (a feeder may read ``../codes.dss``);
    :func:`source_entry` names the entry file among them.

    Raises:
        FeederError: a referenced file does not exist.
    """
    found: dict[Path, str] = {}

    def visit(path: Path, dss_text: bool, where: str) -> None:
        if path in found:
            return
        if not path.is_file():
            raise FeederError(f"{where}: referenced file {path} does not exist")
        text = path.read_text(errors="replace")
        found[path] = text
        if not dss_text:
            return
        for raw in text.splitlines():
            line = raw.split("!")[0].split("//")[0]
            m = _INCLUDE.match(line)
            if m:
                visit(_find_file(path.parent, m.group(2)), m.group(1).lower() != "buscoords"
                      and not m.group(1).lower().startswith("set"), str(path))
            for fm in _FILE_PROP.finditer(line):
                visit(_find_file(path.parent, fm.group(1)), False, str(path))

    visit(dss_file.resolve(), True, str(dss_file))
    root = Path(os.path.commonpath([p.parent for p in found]))
    return {p.relative_to(root).as_posix(): text for p, text in found.items()}


def source_entry(dss_file: Path, files: dict[str, str]) -> str:
    """The entry file's key among :func:`source_files`' paths (it is the first)."""
    return next(iter(files)) if files else dss_file.name


def compile_feeder(dss_file: str | Path) -> None:
    """Compile a DSS file into the OpenDSS engine and solve its base case.

    The base case is solved with the feeder's own controls acting (regulators and
    capacitors settle), then controls are turned off, so that later solves keep the
    state the import recorded.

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
    dss.Text.Command("Set Mode=Snapshot")
    dss.Text.Command("Set MaxIterations=100")
    dss.Text.Command("Set MaxControlIter=100")
    dss.Text.Command("Get ControlMode")
    if (dss.Text.Result() or "").strip().lower() != "off":
        dss.Text.Command("Set ControlMode=Static")
        _command("Solve")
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
                names[f"{m.group(1)}.{m.group(2)}".lower()] = m.group(2)
    return names


def _conductors(node_index: dict[str, int], where: str
                ) -> tuple[list[int | None], list[int], list[str]]:
    """The active element's conductors as OpenDSS connects them.

    Returns:
        The global node of each conductor (None: ground), each conductor's terminal
        (0-based), and each terminal's bus.
    """
    dss = _dss()
    order = dss.CktElement.NodeOrder()
    buses = [b.split(".")[0].lower() for b in dss.CktElement.BusNames()]
    ncond = dss.CktElement.NumConductors()
    nodes: list[int | None] = []
    terms: list[int] = []
    for k, node in enumerate(order):
        bus = buses[k // ncond]
        terms.append(k // ncond)
        nodes.append(None if node == 0 else node_index[f"{bus}.{_phase_of(node, where)}"])
    return nodes, terms, buses


def _yprim(n: int) -> np.ndarray:
    flat = np.asarray(_dss().CktElement.YPrim(), dtype=float)
    return (flat[0::2] + 1j * flat[1::2]).reshape(n, n)


def _read_nodes() -> tuple[list[str], list[float], list[dict[str, Any]], dict[str, int]]:
    dss = _dss()
    ynodes = [n.lower() for n in dss.Circuit.YNodeOrder()]
    bus_order: list[str] = []
    seen: set[str] = set()
    for n in ynodes:
        b = n.split(".")[0]
        if b not in seen:
            seen.add(b)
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
                                 "base_kv_ll": round(kv * math.sqrt(3), 6)}
        if dss.Bus.Coorddefined():
            entry["x"], entry["y"] = float(dss.Bus.X()), float(dss.Bus.Y())
        buses.append(entry)
    index = {n: i for i, n in enumerate(nodes)}
    return nodes, base, buses, index


def _complex_json(y: np.ndarray) -> dict[str, Any]:
    return {"yprim_g": np.round(y.real, 12).tolist(), "yprim_b": np.round(y.imag, 12).tolist()}


class _Importer:
    """One import: walks OpenDSS's elements and writes the feeder document."""

    def __init__(self, path: Path, files: dict[str, str]) -> None:
        self.path = path
        self.dss = _dss()
        self.originals = _original_names(files)
        self.nodes, self.node_base_kv, self.buses, self.index = _read_nodes()
        self.problems: list[str] = []
        self.branches: list[dict[str, Any]] = []
        self.shunts: list[dict[str, Any]] = []
        self.loads: list[dict[str, Any]] = []
        self.ders: list[dict[str, Any]] = []
        self.regulators: list[dict[str, Any]] = []
        self.capacitors: list[dict[str, Any]] = []
        self.switches: list[dict[str, Any]] = []
        self.ignored: dict[str, int] = {}
        self.source_bus = ""

    def orig(self, full: str) -> str:
        """OpenDSS's class name with the element name as the source spells it."""
        cls, _, name = full.partition(".")
        return f"{cls}.{self.originals.get(full.lower(), name)}"

    def run(self) -> None:
        dss = self.dss
        reg_windings = self._regcontrols()
        for el in dss.Circuit.AllElementNames():
            cls = el.split(".", 1)[0].lower()
            dss.Circuit.SetActiveElement(el)
            if cls == "vsource":
                if self.source_bus:
                    self.problems.append(f"{el}: a second voltage source is not supported")
                    continue
                self.source_bus = dss.CktElement.BusNames()[0].split(".")[0].lower()
            elif cls in BRANCH_CLASSES:
                self._branch(el, cls, reg_windings.get(el.lower()))
            elif cls in INJECTION_CLASSES:
                if dss.CktElement.Enabled():
                    self._injection(el, INJECTION_CLASSES[cls])
                else:
                    self.ignored[cls] = self.ignored.get(cls, 0) + 1
            elif cls in CONTROL_CLASSES:
                continue
            else:
                self.problems.append(f"{self.orig(el)}: element kind {cls!r} cannot be modelled")
        if not self.source_bus:
            self.problems.append("the circuit has no voltage source")
        if self.problems:
            raise FeederError("; ".join(self.problems))

    def _regcontrols(self) -> dict[str, tuple[str, int]]:
        """{transformer element (lower): (RegControl name, winding)} of enabled controls."""
        dss = self.dss
        out: dict[str, tuple[str, int]] = {}
        i = dss.RegControls.First()
        while i:
            name = dss.RegControls.Name()
            dss.Circuit.SetActiveElement(f"RegControl.{name}")
            if dss.CktElement.Enabled():
                key = f"transformer.{dss.RegControls.Transformer().lower()}"
                out[key] = (self.orig(f"RegControl.{name}"), int(dss.RegControls.Winding()))
            i = dss.RegControls.Next()
        return out

    def _branch(self, el: str, cls: str, reg: tuple[str, int] | None) -> None:
        dss = self.dss
        enabled = bool(dss.CktElement.Enabled())
        is_switch = cls == "line" and self._is_switch(el)
        if not enabled and not is_switch:
            self.ignored[cls] = self.ignored.get(cls, 0) + 1
            return
        closed = enabled and not any(
            dss.CktElement.IsOpen(t + 1, 0) for t in range(dss.CktElement.NumTerminals()))
        if not enabled and not self._nodes_exist(el):
            # a disabled switch to buses nothing else reaches: OpenDSS has no such nodes
            self.ignored[cls] = self.ignored.get(cls, 0) + 1
            return
        if not closed:
            self._close_for_reading(el)
        restore_states = self._all_steps_on(el) if cls == "capacitor" else None
        conds, terms, buses = _conductors(self.index, el)
        y = _yprim(len(conds))
        keep = [k for k, c in enumerate(conds) if c is not None]
        live_terms = sorted({terms[k] for k in keep})
        live_buses = []
        for t in live_terms:
            if buses[t] not in live_buses:
                live_buses.append(buses[t])
        name = self.orig(el)
        if len(live_buses) == 1:  # a shunt: every other terminal is grounded
            nodes = [conds[k] for k in keep]
            entry = {"name": name, "bus": live_buses[0], "nodes": nodes,
                     "kvar": self._capacitor_kvar(el) if cls == "capacitor" else 0.0,
                     "conductors": nodes, **_complex_json(y[np.ix_(keep, keep)])}
            if cls == "capacitor":
                entry["state_element"] = "capacitor"
                self.capacitors.append(self._capacitor(el, name, live_buses[0], nodes))
            self.shunts.append(entry)
            self._restore_states(el, restore_states)
            if not closed:
                self._restore_open(el, enabled)
            return
        first = live_buses[0]
        t1 = [k for k in keep if buses[terms[k]] == first]
        t2 = [k for k in keep if buses[terms[k]] != first]
        order = t1 + t2
        yk = y[np.ix_(order, order)]
        entry: dict[str, Any] = {
            "name": name,
            "kind": "switch" if is_switch else ("transformer" if cls == "transformer" else
                                                "reactor" if cls == "reactor" else
                                                "capacitor" if cls == "capacitor" else "line"),
            "bus1": first,
            "bus2": live_buses[1],
            "phases": [self.nodes[conds[k]].split(".")[1] for k in t1],  # type: ignore[index]
            "nodes1": [conds[k] for k in t1],
            "nodes2": [conds[k] for k in t2],
            "terminals2": [terms[k] for k in t2],
            **_complex_json(yk),
        }
        if len(live_buses) > 2:
            entry["bus3"] = live_buses[2]
        if cls == "line":
            entry["length_km"] = round(float(dss.Lines.Length())
                                       * _LENGTH_KM.get(int(dss.Lines.Units()), 1.0), 9)
        if reg is not None:
            entry.update(self._tap_model(el, reg, conds, terms, order))
        if is_switch:
            self.switches.append({"name": name, "bus1": first, "bus2": live_buses[1],
                                  "normally_open": not closed})
        self.branches.append(entry)
        self._restore_states(el, restore_states)
        if not closed:
            self._restore_open(el, enabled)

    def _nodes_exist(self, el: str) -> bool:
        dss = self.dss
        buses = [b.split(".")[0].lower() for b in dss.CktElement.BusNames()]
        ncond = dss.CktElement.NumConductors()
        bus_names = self._bus_names
        if not all(b in bus_names for b in buses):
            return False
        self._close_for_reading(el)
        order = dss.CktElement.NodeOrder()
        ok = all(not node or (1 <= node <= 3 and f"{buses[k // ncond]}.{PHASES[node - 1]}"
                 in self.index) for k, node in enumerate(order))
        self._restore_open(el, False)
        return ok

    @cached_property
    def _bus_names(self) -> set[str]:
        return {b["name"] for b in self.buses}

    def _all_steps_on(self, el: str) -> list[int] | None:
        """Close every step of a capacitor to read its full admittance; the old states."""
        dss = self.dss
        dss.Capacitors.Name(el.split(".", 1)[1])
        states = list(dss.Capacitors.States())
        if all(states):
            dss.Circuit.SetActiveElement(el)
            return None
        dss.Capacitors.States([1] * len(states))
        dss.Solution.Solve()
        dss.Circuit.SetActiveElement(el)
        return states

    def _restore_states(self, el: str, states: list[int] | None) -> None:
        if states is None:
            return
        dss = self.dss
        dss.Capacitors.Name(el.split(".", 1)[1])
        dss.Capacitors.States(states)
        dss.Solution.Solve()
        self.capacitors[-1]["closed_steps"] = int(sum(1 for s in states if s)) \
            if self.capacitors and self.capacitors[-1]["name"] == self.orig(el) else 0
        dss.Circuit.SetActiveElement(el)

    def _is_switch(self, el: str) -> bool:
        dss = self.dss
        dss.Lines.Name(el.split(".", 1)[1])
        sw = bool(dss.Lines.IsSwitch())
        dss.Circuit.SetActiveElement(el)
        return sw

    def _close_for_reading(self, el: str) -> None:
        dss = self.dss
        if not dss.CktElement.Enabled():
            dss.Text.Command(f"{el}.enabled=yes")
        dss.Text.Command(f"Close {el} 1")
        dss.Text.Command(f"Close {el} 2")
        dss.Solution.Solve()  # rebuilds the element's admittance
        dss.Circuit.SetActiveElement(el)

    def _restore_open(self, el: str, enabled: bool) -> None:
        dss = self.dss
        if enabled:
            dss.Text.Command(f"Open {el} 1")
        else:
            dss.Text.Command(f"{el}.enabled=no")
        dss.Solution.Solve()

    def _tap_model(self, el: str, reg: tuple[str, int], conds: list[int | None],
                   terms: list[int], order: list[int]) -> dict[str, Any]:
        """The regulated winding's tap range and the admittance as a function of its tap.

        OpenDSS scales the winding's coupling by ``1/tap``: with ``D`` = 1/tap on that
        winding's conductors, ``Yprim(tap) = D (Y1 - S) D + S``, where ``Y1`` is the
        admittance at the neutral tap and ``S`` a small diagonal part that does not scale
        (the anti-float shunt). ``S`` is measured from two taps and the model checked at a
        third against OpenDSS itself.
        """
        dss = self.dss
        ctrl, winding = reg
        tname = el.split(".", 1)[1]
        dss.Transformers.Name(tname)
        dss.Transformers.Wdg(winding)
        tap0 = float(dss.Transformers.Tap())
        lo, hi = float(dss.Transformers.MinTap()), float(dss.Transformers.MaxTap())
        ntaps = int(dss.Transformers.NumTaps())
        step = (hi - lo) / ntaps if ntaps else 0.00625
        keep = [k for k in order]
        on_w = np.array([terms[k] == winding - 1 for k in keep])

        def yprim_at(tap: float) -> np.ndarray:
            dss.Transformers.Name(tname)
            dss.Transformers.Wdg(winding)
            dss.Transformers.Tap(tap)
            dss.Solution.Solve()
            dss.Circuit.SetActiveElement(el)
            return _yprim(len(conds))[np.ix_(keep, keep)]

        y1 = yprim_at(1.0)
        y2 = yprim_at(hi)
        d2 = np.where(on_w, 1.0 / hi, 1.0)
        resid = np.diagonal(y2 - d2[:, None] * y1 * d2[None, :])
        s = np.where(on_w, resid / (1.0 - 1.0 / hi ** 2), 0.0)
        t3 = lo if lo != 1.0 else 1.0 + step
        y3 = yprim_at(t3)
        d3 = np.where(on_w, 1.0 / t3, 1.0)
        model = d3[:, None] * (y1 - np.diag(s)) * d3[None, :] + np.diag(s)
        err = np.abs(model - y3).max() / np.abs(y3).max()
        yprim_at(tap0)
        if err > _TAP_CHECK_TOL:
            raise FeederError(f"{self.orig(el)}: its admittance does not follow the tap model "
                              f"(relative error {err:.2g}); this transformer cannot be modelled")
        bus = self.dss.CktElement.BusNames()[winding - 1].split(".")[0].lower()
        self.regulators.append({
            "name": ctrl, "transformer": self.orig(el), "winding": winding, "bus": bus,
            "tap_min_pu": lo, "tap_max_pu": hi, "num_taps": ntaps,
            "tap_step_pu": round(step, 12), "tap": round((tap0 - 1.0) / step),
        })
        return {"tap_winding": winding, "tap_conductors": [bool(w) for w in on_w],
                "tap_shunt_g": np.round(s.real, 15).tolist(),
                "tap_shunt_b": np.round(s.imag, 15).tolist(),
                **{k: v for k, v in _complex_json(y1).items()}}

    def _capacitor_kvar(self, el: str) -> float:
        dss = self.dss
        dss.Capacitors.Name(el.split(".", 1)[1])
        kvar = float(dss.Capacitors.kvar())
        dss.Circuit.SetActiveElement(el)
        return kvar

    def _capacitor(self, el: str, name: str, bus: str, nodes: list[int | None]) -> dict[str, Any]:
        dss = self.dss
        dss.Capacitors.Name(el.split(".", 1)[1])
        states = list(dss.Capacitors.States())
        steps = int(dss.Capacitors.NumSteps())
        controlled = False
        i = dss.CapControls.First()
        while i:
            if dss.CapControls.Capacitor().lower() == el.split(".", 1)[1].lower():
                controlled = True
            i = dss.CapControls.Next()
        dss.Circuit.SetActiveElement(el)
        return {"name": name, "bus": bus, "nodes": nodes, "kvar": self._capacitor_kvar(el),
                "num_steps": steps, "controlled": controlled,
                "closed_steps": int(sum(1 for s in states if s))}

    def _injection(self, el: str, kind: str) -> None:
        """A load, PV system, generator or storage element: its elements and ratings."""
        dss = self.dss
        conds, _terms, buses = _conductors(self.index, el)
        nph = int(dss.CktElement.NumPhases())
        name = self.orig(el)
        where = name
        delta = self._is_delta(el, kind)
        elements: list[list[int]] = []
        if delta and nph == 3:
            pairs = [(0, 1), (1, 2), (2, 0)]
        elif delta and nph == 1:
            pairs = [(0, 1)]
        elif delta:
            self.problems.append(f"{where}: a {nph}-phase delta connection cannot be modelled")
            return
        else:
            pairs = [(k, nph) for k in range(nph)]
        for a, b in pairs:
            na, nb = conds[a], conds[b] if b < len(conds) else None
            if na is None:
                na, nb = nb, None
            if na is None:
                self.problems.append(f"{where}: an element between ground and ground")
                return
            elements.append([na, -1 if nb is None else nb])
        nodes = sorted({n for pair in elements for n in pair if n >= 0})
        if kind == "load":
            dss.Loads.Name(el.split(".", 1)[1])
            kw, kvar, kv = float(dss.Loads.kW()), float(dss.Loads.kvar()), float(dss.Loads.kV())
            model = int(dss.Loads.Model())
            vmin, vmax = float(dss.Loads.Vminpu()), float(dss.Loads.Vmaxpu())
            cvr = {"cvr_watts": float(dss.Loads.CVRwatts()),
                   "cvr_vars": float(dss.Loads.CVRvars())} if model == 4 else {}
            lname = name.split(".", 1)[1]
        else:
            kw, kvar, kv = self._der_rating(el, kind)
            model, vmin, vmax = 1, 0.0, 10.0
            cvr = {}
            lname = name
            self.ders.append({"name": name, "kind": kind, "bus": buses[0], "nodes": nodes,
                              "kva": abs(complex(kw, kvar))})
        vbase = kv * 1000.0 if (nph == 1 or delta) else kv * 1000.0 / math.sqrt(3.0)
        self.loads.append({
            "name": lname, "kind": kind, "bus": buses[0], "nodes": nodes,
            "conn": "delta" if delta else "wye", "elements": elements,
            "kw": kw, "kvar": kvar, "kv": kv, "v_base_v": vbase, "model": model,
            "vminpu": vmin, "vmaxpu": vmax, **cvr,
        })

    def _is_delta(self, el: str, kind: str) -> bool:
        dss = self.dss
        if kind == "load":
            dss.Loads.Name(el.split(".", 1)[1])
            out = bool(dss.Loads.IsDelta())
        else:
            dss.Text.Command(f"? {el}.conn")
            out = dss.Text.Result().strip().lower().startswith("d")
        dss.Circuit.SetActiveElement(el)
        return out

    def _der_rating(self, el: str, kind: str) -> tuple[float, float, float]:
        """(kW, kvar, kV) of a DER at the solved point, generation negative."""
        dss = self.dss
        dss.Circuit.SetActiveElement(el)
        s = np.asarray(dss.CktElement.Powers(), dtype=float)
        dss.Text.Command(f"? {el}.kv")
        kv = float(dss.Text.Result())
        return float(s[0::2].sum()), float(s[1::2].sum()), kv


def import_feeder(
    dss_file: str | Path,
    pmu_buses: Sequence[str],
    name: str | None = None,
) -> dict[str, Any]:
    """Compile an OpenDSS feeder and return its ``feeder.json`` document.

    Args:
        dss_file: the entry DSS file.
        pmu_buses: buses where PMUs measure the voltage and every branch current.
        name: feeder name; the circuit's name when omitted.

    Raises:
        FeederCompileError: the file does not compile or solve.
        FeederError: a PMU bus does not exist, the feeder is not connected, or an element
            cannot be modelled (named, with its kind).
    """
    path = Path(dss_file).resolve()
    files = source_files(path) if path.is_file() else {}
    compile_feeder(path)
    dss = _dss()
    imp = _Importer(path, files)
    imp.run()
    nodes = imp.nodes
    n = len(nodes)
    # fixed part of the admittance matrix: every branch and shunt but the state elements
    coo: dict[tuple[int, int], complex] = {}
    for br in imp.branches:
        if br["kind"] == "switch" or "tap_winding" in br:
            continue
        _stamp(coo, br["nodes1"] + br["nodes2"], br)
    for sh in imp.shunts:
        if sh.get("state_element") == "capacitor":
            continue
        _stamp(coo, sh["conductors"], sh)
    _check_connected(imp.buses, imp.branches, imp.switches, imp.source_bus)
    injection_buses = {ld["bus"] for ld in imp.loads}
    zero_injection = [b["name"] for b in imp.buses
                      if b["name"] not in injection_buses and b["name"] != imp.source_bus]
    bus_set = {b["name"] for b in imp.buses}
    # "sourcebus" names the source's bus on every feeder, whatever the feeder calls it
    pmu_buses = [imp.source_bus if p.lower() == "sourcebus" and p.lower() not in bus_set
                 else p for p in pmu_buses]
    missing = [p for p in pmu_buses if p.lower() not in bus_set]
    if missing:
        raise FeederError(f"PMU bus {', '.join(missing)} does not exist in {path.name}")
    pmus = []
    for p in pmu_buses:
        b = p.lower()
        pmus.append({"bus": b, "branches": [br["name"] for br in imp.branches
                                             if b in (br["bus1"], br["bus2"])]})
    keys = sorted(coo)
    doc: dict[str, Any] = {
        "format": FORMAT_V2,
        "name": name or dss.Circuit.Name(),
        "frequency_hz": float(dss.Solution.Frequency()),
        "source_bus": imp.source_bus,
        "nodes": nodes,
        "node_base_kv": imp.node_base_kv,
        "buses": imp.buses,
        "ybus": {
            "shape": [n, n],
            "part": "fixed",
            "row": [k[0] for k in keys],
            "col": [k[1] for k in keys],
            "g_s": [round(coo[k].real, 12) for k in keys],
            "b_s": [round(coo[k].imag, 12) for k in keys],
        },
        "branches": imp.branches,
        "shunts": imp.shunts,
        "loads": imp.loads,
        "ders": imp.ders,
        "regulators": imp.regulators,
        "capacitors": imp.capacitors,
        "switches": imp.switches,
        "zero_injection_buses": zero_injection,
        "pmus": pmus,
        "ignored_disabled": imp.ignored,
        "opendss": {
            "entry": source_entry(path, files),
            "files": files,
            "sha256": hashlib.sha256(
                json.dumps(files, sort_keys=True).encode()).hexdigest(),
            "ynode_count": len(dss.Circuit.YNodeOrder()),
        },
    }
    Feeder(doc)  # validates the document
    return doc


def _stamp(coo: dict[tuple[int, int], complex], conds: Sequence[int], el: dict[str, Any]
           ) -> None:
    y = np.asarray(el["yprim_g"], dtype=float) + 1j * np.asarray(el["yprim_b"], dtype=float)
    for a, ia in enumerate(conds):
        for b, ib in enumerate(conds):
            if y[a, b] != 0:
                coo[(ia, ib)] = coo.get((ia, ib), 0j) + complex(y[a, b])


def _check_connected(buses: list[dict[str, Any]], branches: list[dict[str, Any]],
                     switches: list[dict[str, Any]], source: str) -> None:
    """Every bus must reach the source through branches (open switches included)."""
    g = nx.Graph()
    g.add_nodes_from(b["name"] for b in buses)
    for br in branches:
        g.add_edge(br["bus1"], br["bus2"])
        if "bus3" in br:
            g.add_edge(br["bus1"], br["bus3"])
    if not nx.is_connected(g):
        islands = [c for c in nx.connected_components(g) if source not in c]
        shown = ", ".join(sorted(next(iter(islands)))[:5])
        raise FeederError(f"feeder is not connected: buses {shown} are not reached from {source}")


def write_feeder(doc: dict[str, Any], out_dir: str | Path) -> Path:
    """Write a ``feeder.json`` document into ``out_dir``; returns the file path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    p = out / "feeder.json"
    p.write_text(json.dumps(doc, separators=(",", ":")))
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
        self._is_load = np.asarray([not ld.is_der for ld in feeder.loads], dtype=bool)
        self._load_idx = [names.index(ld.name.lower()) + 1 for ld in feeder.loads
                          if not ld.is_der]
        self._der_names = [ld.name for ld in feeder.loads if ld.is_der]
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
        """Set every load's nominal kW and kvar, in the feeder's load order.

        Entries of DERs (PV systems, generators, storage, listed among the loads) are
        skipped: their output is set by their own element.
        """
        loads = _dss().Loads
        p_l = np.asarray(list(p_kw), dtype=float)
        q_l = np.asarray(list(q_kvar), dtype=float)
        if len(p_l) == len(self._is_load):
            p_l, q_l = p_l[self._is_load], q_l[self._is_load]
        for idx, p, q in zip(self._load_idx, p_l, q_l, strict=True):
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
        n = len(self.feeder.loads)
        p = np.empty(n)
        q = np.empty(n)
        for k, ld in enumerate(self.feeder.loads):
            dss.Circuit.SetActiveElement(ld.name if ld.is_der else f"Load.{ld.name}")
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
                f"Vsource.{x}" for x in dss.Vsources.AllNames()] + self._der_names:
            dss.Circuit.SetActiveElement(el)
            if not dss.CktElement.Enabled():
                continue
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

    # --- field conditions: source, controls, discrete states, DERs, loadshapes ---

    def _field(self) -> dict[str, Any]:
        """The controllable elements, from feeder.json where it lists them, else OpenDSS's."""
        cached = getattr(self, "_field_cache", None)
        if cached is not None:
            return cached
        dss = _dss()
        data = self.feeder.data

        def short(name: str) -> str:
            return name.split(".", 1)[1] if "." in name else name

        regs: list[tuple[str, str, int, float]] = []
        if "regulators" in data:
            for r in data["regulators"]:
                regs.append((r["name"], short(r["transformer"]), int(r["winding"]),
                             float(r["tap_step_pu"])))
        else:
            i = dss.RegControls.First()
            while i:
                name, xf, wdg = dss.RegControls.Name(), dss.RegControls.Transformer(), \
                    int(dss.RegControls.TapWinding())
                dss.Transformers.Name(xf)
                dss.Transformers.Wdg(wdg)
                step = (dss.Transformers.MaxTap() - dss.Transformers.MinTap()) / max(
                    dss.Transformers.NumTaps(), 1)
                regs.append((f"RegControl.{name}", xf, wdg, float(step)))
                i = dss.RegControls.Next()
        if "capacitors" in data:
            caps = [short(c["name"]) for c in data["capacitors"]]
        else:
            caps = list(dss.Capacitors.AllNames() or [])
            caps = [c for c in caps if c and c.lower() != "none"]
        if "switches" in data:
            switches = [s["name"] if "." in s["name"] else f"Line.{s['name']}"
                        for s in data["switches"]]
        else:
            switches = []
            i = dss.Lines.First()
            while i:
                if dss.Lines.IsSwitch():
                    switches.append(f"Line.{dss.Lines.Name()}")
                i = dss.Lines.Next()
        if "ders" in data:
            ders = [d["name"] for d in data["ders"]]
        else:
            ders = []
            for cls, coll in (("PVSystem", dss.PVsystems), ("Generator", dss.Generators),
                              ("Storage", getattr(dss, "Storages", None))):
                names = (coll.AllNames() or []) if coll is not None else []
                ders += [f"{cls}.{n}" for n in names if n and n.lower() != "none"]
        pvs = [d for d in ders if d.lower().startswith("pvsystem.")]
        self._field_cache = {"regulators": regs, "capacitors": caps, "switches": switches,
                             "ders": ders, "pv": pvs}
        return self._field_cache

    @property
    def regulator_names(self) -> list[str]:
        """Names of the tap-changing regulators, the column order of :meth:`taps`."""
        return [r[0] for r in self._field()["regulators"]]

    @property
    def capacitor_names(self) -> list[str]:
        """Capacitor element names, the column order of :meth:`capacitor_states`."""
        return [f"Capacitor.{c}" for c in self._field()["capacitors"]]

    @property
    def switch_names(self) -> list[str]:
        """Switch element names, the column order of :meth:`switch_states`."""
        return list(self._field()["switches"])

    @property
    def der_names(self) -> list[str]:
        """DER element names (PVSystem, Generator, Storage), the order of :meth:`der_powers`."""
        return list(self._field()["ders"])

    @property
    def pv_names(self) -> list[str]:
        """The feeder's own PVSystem elements."""
        return list(self._field()["pv"])

    def set_control_mode(self, mode: str) -> None:
        """``off``: taps and capacitors stay put; ``static``: controls act in every solve."""
        if mode not in ("off", "static"):
            raise FeederError(f"control mode '{mode}' is not 'off' or 'static'")
        _command(f"Set ControlMode={'Off' if mode == 'off' else 'Static'}")
        _command("Set MaxControlIter=100")

    def source_pu(self) -> float:
        """The (first) Vsource's ``pu`` setting."""
        dss = _dss()
        dss.Vsources.First()
        return float(dss.Vsources.PU())

    def set_source_pu(self, pu: float) -> None:
        """Set the (first) Vsource's ``pu``: the transmission-side voltage."""
        dss = _dss()
        dss.Vsources.First()
        dss.Vsources.PU(float(pu))

    def taps(self) -> np.ndarray:
        """Each regulator's tap position in steps from neutral (int)."""
        dss = _dss()
        out = np.zeros(len(self._field()["regulators"]), dtype=np.int32)
        for k, (_name, xf, wdg, step) in enumerate(self._field()["regulators"]):
            dss.Transformers.Name(xf)
            dss.Transformers.Wdg(wdg)
            out[k] = round((dss.Transformers.Tap() - 1.0) / step)
        return out

    def set_taps(self, taps: Sequence[int]) -> None:
        """Put every regulator at a tap position (steps from neutral)."""
        dss = _dss()
        for (_name, xf, wdg, step), t in zip(self._field()["regulators"], taps, strict=True):
            dss.Transformers.Name(xf)
            dss.Transformers.Wdg(wdg)
            dss.Transformers.Tap(1.0 + int(t) * step)

    def capacitor_states(self) -> np.ndarray:
        """Each capacitor's number of closed steps (0 = open; 1 = closed for one-step banks).

        A CapControl opens a one-step bank by opening its terminal: that counts as open.
        """
        dss = _dss()
        out = np.zeros(len(self._field()["capacitors"]), dtype=np.int8)
        for k, name in enumerate(self._field()["capacitors"]):
            dss.Capacitors.Name(name)
            steps = sum(1 for s in dss.Capacitors.States() if int(s))
            dss.Circuit.SetActiveElement(f"Capacitor.{name}")
            out[k] = 0 if dss.CktElement.IsOpen(1, 0) else steps
        return out

    def set_capacitor_states(self, closed_steps: Sequence[int]) -> None:
        """Close the first ``closed_steps`` steps of each capacitor and open the others."""
        dss = _dss()
        for name, c in zip(self._field()["capacitors"], closed_steps, strict=True):
            dss.Capacitors.Name(name)
            n = int(dss.Capacitors.NumSteps())
            if int(c) <= 0:
                dss.Capacitors.Open()
                continue
            dss.Capacitors.Close()  # closes the terminal and every step
            if int(c) < n:
                states = " ".join("1" if k < int(c) else "0" for k in range(n))
                _command(f"Capacitor.{name}.states=[{states}]")

    def switch_states(self) -> np.ndarray:
        """Each switch's state: True when closed (enabled, no conductor open)."""
        dss = _dss()
        out = np.zeros(len(self._field()["switches"]), dtype=bool)
        for k, name in enumerate(self._field()["switches"]):
            dss.Circuit.SetActiveElement(name)
            out[k] = bool(dss.CktElement.Enabled()) and not (
                dss.CktElement.IsOpen(1, 0) or dss.CktElement.IsOpen(2, 0))
        return out

    def set_state(self, state: FeederState) -> None:
        """Put the compiled feeder in a discrete state: taps, capacitors and switches."""
        self.set_taps(state.taps)
        self.set_capacitor_states(state.capacitors)
        dss = _dss()
        for sw, closed in zip(self.feeder.switches, state.switches, strict=True):
            dss.Text.Command(f"{'Close' if closed else 'Open'} {sw.name} 1")

    def sample(self, plan: Any, rng: np.random.Generator | None = None,
               state: FeederState | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A plan's measurements of the solved point: (node voltages p.u., values, sigmas).

        Args:
            plan: the measurement plan (:class:`grid.measurements.MeasurementPlan`).
            rng: noise generator; None draws none.
            state: the discrete state the point was solved in (its tap, capacitor and
                switch measurements); the feeder's imported state when None.
        """
        v = self.voltages_v() / self.feeder.v_base_v
        lp, lq = self.load_powers()
        st = state or self.feeder.default_state
        states = {"taps": np.array([st.taps]), "capacitors": np.array([st.capacitors]),
                  "switches": np.array([st.switches])}
        vals, sig = plan.sample(v[None], self.branch_currents_a()[None], lp[None], lq[None],
                                rng, states=states)
        return v, vals[0], sig[0]

    def reset_controls(self) -> None:
        """Clear every RegControl's and CapControl's pending actions and timers.

        CapControl dead times are set to 0 as well: in a static solution a dead time only
        delays a reclose against the other controls' actions, by an amount that depends on
        when the bank last opened, a memory that the taps and capacitor states do not
        carry. A 15-minute step is longer than any dead time, so nothing else changes.
        """
        dss = _dss()
        for coll in (dss.RegControls, dss.CapControls):
            i = coll.First()
            while i:
                coll.Reset()
                if coll is dss.CapControls:
                    coll.DeadTime(0.0)
                i = coll.Next()

    def set_pv_rating(self, pmpp_kw: Sequence[float]) -> None:
        """Give each of the feeder's PVSystems a new Pmpp (kW at 1 kW/m²).

        The inverter's kVA is scaled by the same factor, so its ratio to Pmpp is kept.
        """
        dss = _dss()
        for name, pmpp in zip(self.pv_names, pmpp_kw, strict=True):
            dss.PVsystems.Name(name.split(".", 1)[1])
            old_p, old_s = float(dss.PVsystems.Pmpp()), float(dss.PVsystems.kVARated())
            ratio = old_s / old_p if old_p > 0 else 1.1
            dss.PVsystems.Pmpp(float(pmpp))
            dss.PVsystems.kVARated(max(float(pmpp) * ratio, 1e-6))

    def set_irradiance(self, kw_per_m2: float) -> None:
        """Set the irradiance (kW/m²) every one of the feeder's PVSystems sees."""
        dss = _dss()
        for name in self.pv_names:
            dss.PVsystems.Name(name.split(".", 1)[1])
            dss.PVsystems.Irradiance(float(kw_per_m2))

    def der_powers(self) -> tuple[np.ndarray, np.ndarray]:
        """Each DER's P (kW) and Q (kvar), consumption positive (generation negative)."""
        dss = _dss()
        names = self.der_names
        p = np.zeros(len(names))
        q = np.zeros(len(names))
        for k, name in enumerate(names):
            dss.Circuit.SetActiveElement(name)
            s = np.asarray(dss.CktElement.Powers(), dtype=float)
            ncond = dss.CktElement.NumConductors()
            p[k] = s[0:2 * ncond:2].sum()
            q[k] = s[1:2 * ncond:2].sum()
        return p, q

    def load_shapes(self) -> list[Any]:
        """Each feeder load's own OpenDSS loadshape (yearly, else daily), or None.

        Returns:
            One :class:`training.profiles.LoadShape` or None per load, feeder load order.
        """
        from training.profiles import LoadShape

        dss = _dss()
        read: dict[str, LoadShape] = {}
        out: list[LoadShape | None] = []
        names = [x.lower() for x in dss.Loads.AllNames()]
        for ld in self.feeder.loads:
            if ld.is_der:
                out.append(None)
                continue
            dss.Loads.Idx(names.index(ld.name.lower()) + 1)
            name = (dss.Loads.Yearly() or dss.Loads.Daily() or "").lower()
            if not name or name == "default":
                out.append(None)
                continue
            if name not in read:
                dss.LoadShape.Name(name)
                npts = int(dss.LoadShape.Npts())
                pm = np.asarray(dss.LoadShape.PMult(), dtype=float)[:npts]
                qm = np.asarray(dss.LoadShape.QMult(), dtype=float)
                qm = qm[:npts] if len(qm) >= npts and npts > 1 else np.zeros(0)
                interval = float(dss.LoadShape.HrInterval())
                hours = None
                if interval <= 0:
                    hours = np.asarray(dss.LoadShape.TimeArray(), dtype=float)[:npts]
                read[name] = LoadShape(name=name, interval_h=interval, p_mult=pm, q_mult=qm,
                                       use_actual=bool(dss.LoadShape.UseActual()), hours=hours)
            out.append(read[name])
        return out

    def pv_ratings(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each of the feeder's PVSystems' Pmpp (kW), inverter kVA and irradiance (kW/m²)."""
        dss = _dss()
        out = np.zeros((3, len(self.pv_names)))
        for k, name in enumerate(self.pv_names):
            dss.PVsystems.Name(name.split(".", 1)[1])
            out[:, k] = (dss.PVsystems.Pmpp(), dss.PVsystems.kVARated(),
                         dss.PVsystems.Irradiance())
        return out[0], out[1], out[2]
