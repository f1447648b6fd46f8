"""Time-series three-phase power flows: a year as its conditions say, through OpenDSS.

The year's inputs come from its conditions (:mod:`training.conditions`): load profiles
(BDEW or the feeder's own loadshapes), the substation (Vsource) voltage, PV (on the
feeder's PVSystems or behind the loads' meters) and the control mode. The year is cut into
chunks of steps; each chunk runs in a worker that compiles the feeder's embedded OpenDSS
source once and then, step by step, sets every load and the source, solves (controls off,
or OpenDSS ControlMode=Static: RegControls and CapControls act until settled within the
step, and their taps and states carry over to the next) and reads the node voltages,
discrete states, PMU branch currents and the loads' actual powers. Chunks run in local
worker processes or on a Dask cluster; see :func:`simulate` for how the control state
crosses chunk boundaries.

The truth is written under ``DIR/truth/``::

    voltages.npy       (steps, nodes) complex node voltages, per unit of each node's base
    pmu_currents.npy   (steps, k) complex PMU branch currents in A (see metadata labels)
    load_p_kw.npy      (steps, loads) actual load active power (net of behind-the-meter
                       PV), kW
    load_q_kvar.npy    (steps, loads) actual load reactive power, kvar
    source_pu.npy      (steps,) Vsource pu of each step
    taps.npy           (steps, regulators) int tap steps from neutral (metadata regulators)
    capacitors.npy     (steps, capacitors) int8 closed steps, 0 = open (metadata capacitors)
    switches.npy       (steps, switches) bool closed (metadata switches)
    der_p_kw.npy       (steps, ders) DER active power, consumption positive (metadata ders)
    der_q_kvar.npy     (steps, ders) DER reactive power
    metadata.json      feeder hash, seed, conditions, operation counts, versions, labels
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from grid.errors import DsseError
from grid.feeder import Feeder
from training.conditions import Conditions, load_conditions
from training.profiles import (
    ProfileConfig,
    Profiles,
    apply_load_shapes,
    clear_sky_year,
    cloud_index,
    make_profiles,
    source_profile,
)

TRUTH_DIR = "truth"
TOLERANCE = 1e-10  # OpenDSS convergence tolerance: Y V = I holds to about this
VLOW_PU = 0.50  # OpenDSS's default Vlowpu: below it every load is constant impedance


@dataclass
class Truth:
    """The simulated truth of a feeder (arrays indexed by step).

    The discrete and source arrays are None for folders simulated before they existed.
    """

    voltages_pu: np.ndarray
    pmu_currents_a: np.ndarray
    load_p_kw: np.ndarray
    load_q_kvar: np.ndarray
    metadata: dict[str, Any]
    source_pu: np.ndarray | None = None
    taps: np.ndarray | None = None
    capacitors: np.ndarray | None = None
    switches: np.ndarray | None = None
    der_p_kw: np.ndarray | None = None
    der_q_kvar: np.ndarray | None = None

    @property
    def steps(self) -> int:
        """Number of simulated steps."""
        return int(self.voltages_pu.shape[0])

    @classmethod
    def load(cls, model_dir: str | Path, mmap: bool = True) -> Truth:
        """Read the truth written by :func:`simulate`.

        Raises:
            DsseError: no truth under the folder.
        """
        d = Path(model_dir) / TRUTH_DIR
        meta = d / "metadata.json"
        if not meta.is_file():
            raise DsseError(f"no simulated truth in {d}: run 'dsse simulate {model_dir}' first")
        mode = "r" if mmap else None
        extra = {name: np.load(d / f"{name}.npy", mmap_mode=mode)
                 for name in _OPTIONAL if (d / f"{name}.npy").is_file()}
        return cls(
            voltages_pu=np.load(d / "voltages.npy", mmap_mode=mode),
            pmu_currents_a=np.load(d / "pmu_currents.npy", mmap_mode=mode),
            load_p_kw=np.load(d / "load_p_kw.npy", mmap_mode=mode),
            load_q_kvar=np.load(d / "load_q_kvar.npy", mmap_mode=mode),
            metadata=json.loads(meta.read_text()),
            **extra,
        )


def pmu_current_labels(feeder: Feeder) -> list[dict[str, str]]:
    """What each column of ``pmu_currents`` is: PMU bus, branch, phase."""
    out = []
    for pmu in feeder.pmus:
        for name in pmu.branches:
            br = feeder.branch(name)
            nodes = br.nodes1 if br.bus1 == pmu.bus else br.nodes2
            for n in nodes:
                out.append({"bus": pmu.bus, "element": br.name, "phase": feeder.node_phase[n]})
    return out


class LoadPowerModel:
    """Every load's actual P and Q from the node voltages, as OpenDSS's load models give.

    Model 1 is constant PQ between ``vminpu`` and ``vmaxpu``, constant impedance above,
    and below ``vminpu`` a current magnitude interpolated linearly towards the constant
    impedance current at ``VLOW_PU``; model 2 is constant impedance; model 5 constant
    current magnitude (interpolated the same way below ``vminpu``). Each
    element of a load (a phase to ground for wye, a phase pair for delta) draws an equal
    share of the set point.
    """

    def __init__(self, feeder: Feeder) -> None:
        a: list[int] = []
        b: list[int] = []
        owner: list[int] = []
        share: list[float] = []
        vbase: list[float] = []
        for k, ld in enumerate(feeder.loads):
            if ld.model not in (1, 2, 5):
                raise DsseError(f"load {ld.name}: OpenDSS load model {ld.model} is not supported")
            terms = ld.terminals
            for n1, n2 in terms:
                a.append(n1)
                b.append(-1 if n2 is None else n2)
                owner.append(k)
                share.append(1.0 / len(terms))
                vbase.append(ld.v_base_v)
        self.a = np.asarray(a)
        self.b = np.asarray(b)
        self.owner = np.asarray(owner)
        self.share = np.asarray(share)
        self.vbase = np.asarray(vbase)
        self.model = np.asarray([feeder.loads[k].model for k in owner])
        self.vmin = np.asarray([feeder.loads[k].vminpu for k in owner])
        self.vmax = np.asarray([feeder.loads[k].vmaxpu for k in owner])
        self.n_loads = len(feeder.loads)

    def powers(self, v_v: np.ndarray, p_kw: np.ndarray, q_kvar: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """(steps, loads) P in kW and Q in kvar from (steps, nodes) voltages in volts."""
        with np.errstate(divide="ignore", invalid="ignore"):  # DER rows: vminpu 0
            return self._powers(v_v, p_kw, q_kvar)

    def _powers(self, v_v: np.ndarray, p_kw: np.ndarray, q_kvar: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        va = v_v[:, self.a]
        vb = np.where(self.b >= 0, v_v[:, np.maximum(self.b, 0)], 0.0)
        r = np.abs(va - vb) / self.vbase
        rmin, rlow = self.vmin, VLOW_PU
        m1, m5 = self.model == 1, self.model == 5
        # between vlowpu and vminpu OpenDSS interpolates the current magnitude linearly
        # from the constant-Z current at vlowpu to the model's own at vminpu
        interp_pq = r * (rlow + (1.0 / rmin - rlow) * (r - rlow) / (rmin - rlow))
        interp_i = r * (rlow + (1.0 - rlow) * (r - rlow) / (rmin - rlow))
        factor = np.ones_like(r)
        factor = np.where(m1 & (r <= rmin), interp_pq, factor)
        factor = np.where(m1 & (r > self.vmax), (r / self.vmax) ** 2, factor)
        factor = np.where(m5, np.where(r <= rmin, interp_i, r), factor)
        factor = np.where((self.model == 2) | (r <= rlow), r**2, factor)
        s0 = (p_kw + 1j * q_kvar)[:, self.owner] * self.share
        s = s0 * factor
        out = np.zeros((v_v.shape[0], self.n_loads), dtype=complex)
        np.add.at(out.T, self.owner, s.T)
        return out.real, out.imag


def pmu_current_model(feeder: Feeder) -> np.ndarray:
    """Rows of the branch primitives that give the PMU currents: ``I = V @ rows.T``.

    Returns:
        (k, nodes) complex matrix, one row per :func:`pmu_current_labels` entry.
    """
    rows = []
    for pmu in feeder.pmus:
        for name in pmu.branches:
            br = feeder.branch(name)
            term = range(len(br.nodes1)) if br.bus1 == pmu.bus else range(
                len(br.nodes1), len(br.nodes))
            for r in term:
                row = np.zeros(feeder.n_nodes, dtype=complex)
                np.add.at(row, list(br.nodes), br.yprim_s[r])
                rows.append(row)
    return np.asarray(rows).reshape(len(rows), feeder.n_nodes)


_WORKER_PF: dict[str, Any] = {}


def _power_flow(feeder_doc: dict[str, Any], fresh: bool = False) -> Any:
    """This process's compiled feeder (compiled once, reused while it stays compiled).

    Args:
        feeder_doc: the ``feeder.json`` document.
        fresh: compile anew if a chunk has run on this process's compile.
    """
    import opendssdirect as dss

    from training.opendss import PowerFlow

    feeder = Feeder(feeder_doc)
    key = feeder.sha256
    pf = _WORKER_PF.get(key)
    # another PowerFlow (a test's, a bench's) may have compiled another circuit meanwhile
    if pf is not None and ((fresh and pf.ran_chunk) or dss.Circuit.Name() != pf.circuit_name
                           or dss.Basic.DataPath() != pf.circuit_path):
        pf = None
    if pf is None:
        pf = PowerFlow(feeder)
        dss.Text.Command(f"Set Tolerance={TOLERANCE}")
        dss.Text.Command("Set MaxIterations=50")
        pf.circuit_name = dss.Circuit.Name()
        pf.circuit_path = dss.Basic.DataPath()  # each compile has its own folder
        pf.ran_chunk = False
        pmpp, kva, irr = pf.pv_ratings()
        pf.initial = {"taps": pf.taps(), "capacitors": pf.capacitor_states(),
                      "source_pu": pf.source_pu(), "pv_pmpp_kw": pmpp, "pv_kva": kva,
                      "irradiance": irr}
        _WORKER_PF.clear()
        _WORKER_PF[key] = pf
    return pf


def _prepare(pf: Any, setup: dict[str, Any], start: dict[str, np.ndarray] | None) -> None:
    """Put a (possibly reused) compiled feeder into the chunk's setup and start state.

    Only what differs is set, so that a laboratory run leaves the compiled circuit as it is.
    """
    import opendssdirect as dss

    init = pf.initial
    mode = setup.get("controls", "off")
    if (dss.Solution.ControlMode() != -1) != (mode != "off"):  # -1: OpenDSS's CONTROLSOFF
        pf.set_control_mode(mode)
    if pf.source_pu() != init["source_pu"]:
        pf.set_source_pu(init["source_pu"])
    pmpp = np.asarray(setup.get("pv_pmpp_kw", init["pv_pmpp_kw"]), dtype=float)
    now, _kva, irr = pf.pv_ratings()
    if not np.array_equal(now, pmpp):
        pf.set_pv_rating(pmpp)
    if not np.array_equal(irr, init["irradiance"]):
        for name, g in zip(pf.pv_names, init["irradiance"], strict=True):
            dss.PVsystems.Name(name.split(".", 1)[1])
            dss.PVsystems.Irradiance(float(g))
    if mode != "off":  # clears pending actions (a CapControl's puts its bank to normal)
        pf.reset_controls()
    state = start if start is not None else init
    if not np.array_equal(pf.taps(), state["taps"]):
        pf.set_taps(state["taps"])
    if not np.array_equal(pf.capacitor_states(), state["capacitors"]):
        pf.set_capacitor_states(state["capacitors"])


def _state_dependent_pmu(pf: Any) -> bool:
    """True when a PMU branch is a regulator's transformer (its admittance moves with taps)."""
    feeder = pf.feeder
    xfs = {f"transformer.{r[1].lower()}" for r in pf._field()["regulators"]}
    return any(name.lower() in xfs or f"transformer.{name.lower()}" in xfs
               for pmu in feeder.pmus for name in pmu.branches)


def run_chunk(feeder_doc: dict[str, Any], p_kw: np.ndarray, q_kvar: np.ndarray,
              with_extras: bool = True, source_pu: np.ndarray | None = None,
              irradiance: np.ndarray | None = None, setup: dict[str, Any] | None = None,
              start: dict[str, np.ndarray] | None = None,
              until: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
    """Solve a chunk of steps in order; returns the per-step truth arrays.

    Args:
        feeder_doc: the ``feeder.json`` document.
        p_kw: (steps, loads) load set points (net of behind-the-meter PV), kW.
        q_kvar: (steps, loads) reactive set points, kvar.
        with_extras: compute PMU currents and actual load powers.
        source_pu: (steps,) Vsource ``pu`` of each step; the compiled one when None.
        irradiance: (steps,) irradiance (kW/m²) of the feeder's PVSystems; as compiled
            when None.
        setup: ``controls`` (``off``/``static``) and ``pv_pmpp_kw`` (PVSystem ratings).
        start: tap positions and capacitor states to start from; the compiled ones when None.
        until: another run's per-step ``taps`` and ``capacitors`` for the same steps: stop
            after the first step whose state equals it (from there on both runs agree).

    Returns:
        The arrays of :class:`Truth` plus ``_start_taps``/``_start_capacitors``, the state
        the chunk started from.
    """
    setup = setup or {}
    controls = setup.get("controls", "off") != "off"
    # controls keep memories of their own beyond taps and states (armed actions, the
    # regulators' and banks' last operations): a chunk with controls acting starts from a
    # fresh compile, so that it depends on its start state and inputs alone
    pf = _power_flow(feeder_doc, fresh=controls)
    pf.ran_chunk = True
    feeder = pf.feeder
    _prepare(pf, setup, start)
    steps = p_kw.shape[0]
    v = np.empty((steps, feeder.n_nodes), dtype=complex)
    n_i = len(pmu_current_labels(feeder))
    base = feeder.v_base_v
    n_reg, n_cap = len(pf.regulator_names), len(pf.capacitor_names)
    n_sw, n_der = len(pf.switch_names), len(pf.der_names)
    taps = np.empty((steps, n_reg), dtype=np.int32)
    caps = np.empty((steps, n_cap), dtype=np.int8)
    sw = np.empty((steps, n_sw), dtype=bool)
    der_p = np.zeros((steps, n_der))
    der_q = np.zeros((steps, n_der))
    read_currents = with_extras and _state_dependent_pmu(pf)
    # load models other than 1, 2 and 5 (CVR, ZIP, ...): their powers as OpenDSS solved them
    read_loads = with_extras and any(ld.model not in (1, 2, 5) for ld in feeder.loads)
    lp_dss = np.empty(p_kw.shape) if read_loads else None
    lq_dss = np.empty(q_kvar.shape) if read_loads else None
    cur_dss = np.empty((steps, n_i), dtype=complex) if read_currents else None
    src = np.full(steps, pf.initial["source_pu"]) if source_pu is None else \
        np.asarray(source_pu, dtype=float)
    start_taps = pf.taps()
    start_caps = pf.capacitor_states()
    done = steps
    for k in range(steps):
        pf.set_loads(p_kw[k], q_kvar[k])
        if source_pu is not None:
            pf.set_source_pu(src[k])
        if irradiance is not None:
            pf.set_irradiance(irradiance[k])
        pf.solve()
        v[k] = pf.voltages_v()
        if controls or k == 0:
            taps[k] = pf.taps()
            caps[k] = pf.capacitor_states()
            sw[k] = pf.switch_states()
        else:  # controls off: nothing discrete moves
            taps[k], caps[k], sw[k] = taps[0], caps[0], sw[0]
        if cur_dss is not None:
            cur_dss[k] = pf.branch_currents_a()
        if lp_dss is not None and lq_dss is not None:
            lp_dss[k], lq_dss[k] = pf.load_powers()
        if n_der:
            der_p[k], der_q[k] = pf.der_powers()
        if (until is not None and np.array_equal(taps[k], until["taps"][k])
                and np.array_equal(caps[k], until["capacitors"][k])):
            done = k + 1
            break
    v, p_kw, q_kvar = v[:done], p_kw[:done], q_kvar[:done]
    # currents and load powers follow exactly from the voltages (tests check them
    # against OpenDSS's own element readings); through tap-changing branches they are
    # OpenDSS's own readings
    if with_extras:
        cur = cur_dss[:done] if cur_dss is not None else v @ pmu_current_model(feeder).T
        if lp_dss is not None and lq_dss is not None:
            lp, lq = lp_dss[:done], lq_dss[:done]
        else:
            lp, lq = LoadPowerModel(feeder).powers(v, p_kw, q_kvar)
        der_cols = [k for k, ld in enumerate(feeder.loads) if ld.is_der]
        if der_cols:  # DERs listed among the loads: their output as OpenDSS solved it
            pos = {n.lower(): i for i, n in enumerate(pf.der_names)}
            src_cols = [pos[feeder.loads[k].name.lower()] for k in der_cols]
            lp[:, der_cols] = der_p[:done][:, src_cols]
            lq[:, der_cols] = der_q[:done][:, src_cols]
    else:
        cur = np.zeros((done, n_i), dtype=complex)
        lp = np.zeros_like(p_kw)
        lq = np.zeros_like(q_kvar)
    v /= base
    return {"voltages_pu": v, "pmu_currents_a": cur, "load_p_kw": lp, "load_q_kvar": lq,
            "source_pu": src[:done], "taps": taps[:done], "capacitors": caps[:done],
            "switches": sw[:done], "der_p_kw": der_p[:done], "der_q_kvar": der_q[:done],
            "_start_taps": start_taps, "_start_capacitors": start_caps}


def bare_loop(feeder: Feeder, p_kw: np.ndarray, q_kvar: np.ndarray) -> float:
    """Seconds for a plain OpenDSS loop over the steps: set loads, solve, read voltages."""
    import opendssdirect as dss

    from training.opendss import PowerFlow

    pf = PowerFlow(feeder)
    dss.Text.Command(f"Set Tolerance={TOLERANCE}")
    t0 = time.perf_counter()
    for k in range(p_kw.shape[0]):
        pf.set_loads(p_kw[k], q_kvar[k])
        dss.Solution.Solve()
        dss.Circuit.AllBusVolts()
    return time.perf_counter() - t0


def _chunks(n: int, size: int) -> list[slice]:
    return [slice(a, min(a + size, n)) for a in range(0, n, size)]


@dataclass
class YearInputs:
    """Everything a year's power flows are driven by, per step.

    Attributes:
        profiles: the load demand (before behind-the-meter PV).
        p_kw: (steps, loads) load set points, net of behind-the-meter PV, kW.
        q_kvar: (steps, loads) reactive set points, kvar.
        source_pu: (steps,) Vsource ``pu``; None keeps the compiled one.
        irradiance: (steps,) kW/m² on the feeder's own PVSystems; None when not driven.
        pv_kw: (steps,) total PV output available (at unity power factor), kW.
        setup: control mode and PVSystem ratings, the same for every step.
        conditions: the conditions these came from.
        info: a description for the metadata.
    """

    profiles: Profiles
    p_kw: np.ndarray
    q_kvar: np.ndarray
    source_pu: np.ndarray | None
    irradiance: np.ndarray | None
    pv_kw: np.ndarray | None
    setup: dict[str, Any]
    conditions: Conditions
    info: dict[str, Any]

    def part(self, idx: slice | np.ndarray) -> dict[str, Any]:
        """The keyword arguments of :func:`run_chunk` for some steps."""
        return {"p_kw": self.p_kw[idx], "q_kvar": self.q_kvar[idx],
                "source_pu": None if self.source_pu is None else self.source_pu[idx],
                "irradiance": None if self.irradiance is None else self.irradiance[idx],
                "setup": self.setup}


def year_inputs(feeder: Feeder, conditions: Conditions | None = None,
                config: ProfileConfig | None = None) -> YearInputs:
    """The year's loads, source voltage, PV and control setup under some conditions.

    Args:
        feeder: the feeder.
        conditions: the conditions; the laboratory setting when None.
        config: profile settings; from the conditions' seed and sigma when None.
    """
    cond = conditions or Conditions.lab()
    cfg = config or cond.profile_config()
    profiles = make_profiles(feeder, cfg)
    steps = profiles.p_kw.shape[0]
    info: dict[str, Any] = {"control_mode": cond.controls}
    if cond.loads == "feeder":
        shapes = _power_flow(feeder.data).load_shapes()
        profiles, used = apply_load_shapes(profiles, feeder, shapes)
        info["loads_following_feeder_loadshapes"] = used
    p_kw, q_kvar = profiles.p_kw, profiles.q_kvar
    source = None
    if cond.source == "profile":
        source = source_profile(steps, cond.source_min_pu, cond.source_max_pu, cond.seed,
                                cond.source_daily_share, cond.source_drift_tau_hours)
    setup: dict[str, Any] = {"controls": cond.controls}
    irr = pv_kw = None
    if cond.pv_share > 0:
        g = clear_sky_year(profiles.start, steps, cond.timezone, cond.latitude_deg,
                           cond.longitude_deg, cond.altitude_m, cond.pv_tilt_deg,
                           cond.pv_azimuth_deg)
        if cond.clouds:
            g = g * cloud_index(steps, cond.seed)
        demand = np.asarray([not ld.is_der for ld in feeder.loads], dtype=bool)
        peak_kw = float(profiles.p_kw[:, demand].sum(axis=1).max())
        capacity_kw = cond.pv_share * peak_kw
        pf = _power_flow(feeder.data)
        pv_names = pf.pv_names
        if pv_names:
            own = np.asarray([d.get("kva", 0.0) for d in feeder.data["ders"]
                              if d["name"] in pv_names], dtype=float) \
                if "ders" in feeder.data else pf.initial["pv_pmpp_kw"]
            w = own / own.sum() if own.sum() > 0 else np.full(len(pv_names), 1 / len(pv_names))
            setup["pv_pmpp_kw"] = (capacity_kw * w).tolist()
            irr = g
            placement = "the feeder's own PVSystems (Pmpp and kVA scaled)"
        else:
            kw = np.array([ld.kw if not ld.is_der else 0.0 for ld in feeder.loads])
            w = kw / kw.sum()
            p_kw = p_kw - g[:, None] * capacity_kw * w[None, :]
            placement = "behind the meter of every load, by its nominal kW (net load metered)"
        pv_kw = g * capacity_kw
        info["pv"] = {"capacity_kw": round(capacity_kw, 3), "peak_load_kw": round(peak_kw, 3),
                      "placement": placement, "irradiance": "pvlib Ineichen clear sky, plane "
                      "of array" + (" x seeded cloud index" if cond.clouds else "")}
    return YearInputs(profiles=profiles, p_kw=p_kw, q_kvar=q_kvar, source_pu=source,
                      irradiance=irr, pv_kw=pv_kw, setup=setup, conditions=cond, info=info)


def _splice(spec: dict[str, np.ndarray], redo: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A chunk re-run from the right start state until it met the speculative run."""
    k = redo["voltages_pu"].shape[0]
    return {key: (redo[key] if key.startswith("_") else
                  np.concatenate([redo[key], spec[key][k:]])) for key in spec}


def _same_state(prev: dict[str, np.ndarray], nxt: dict[str, np.ndarray]) -> bool:
    return (np.array_equal(prev["taps"][-1], nxt["_start_taps"])
            and np.array_equal(prev["capacitors"][-1], nxt["_start_capacitors"]))


def _final_state(r: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {"taps": r["taps"][-1], "capacitors": r["capacitors"][-1]}


def simulate(
    model_dir: str | Path,
    snapshots: int | None = None,
    config: ProfileConfig | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    chunk_size: int = 1000,
    progress: bool = True,
    write: bool = True,
    conditions: Conditions | None = None,
) -> Truth:
    """Simulate the year (or its first ``snapshots`` steps) and write the truth.

    With controls acting the state (taps, capacitors) carries from step to step, also
    across chunks: every chunk first runs in parallel from the compiled state; then, in
    order, a chunk whose start differs from the state the previous chunk ended in is
    re-run from that state until its state meets the first run's (from there on the two
    agree), so the result is the sequential year's whatever the chunking.

    Args:
        model_dir: folder holding ``feeder.json``; the truth goes to ``model_dir/truth``.
        snapshots: number of steps from the start of the year; all 35,040 when None.
        config: profile settings (seed, variability); the conditions' when None.
        workers: local worker processes; the core count when None.
        scheduler: address of a Dask scheduler; chunks are sent there instead.
        chunk_size: steps per chunk.
        progress: show a progress bar.
        write: write the arrays under ``model_dir/truth``.
        conditions: how the year runs; ``model_dir/conditions.json`` when None, and the
            laboratory setting when the folder has none.

    Raises:
        FeederError: the feeder is unusable.
        FeederCompileError: a power flow does not converge.
    """
    from tqdm import tqdm

    model_dir = Path(model_dir)
    feeder = Feeder.load(model_dir)
    cond = conditions or load_conditions(model_dir) or Conditions.lab()
    if config is not None:
        cond = replace(cond, seed=config.seed, sigma=config.sigma)
    inputs = year_inputs(feeder, cond, config)
    total = inputs.p_kw.shape[0]
    n = total if snapshots is None else min(int(snapshots), total)
    if n <= 0:
        raise DsseError("--snapshots must be at least 1")
    parts = _chunks(n, chunk_size)
    results: list[dict[str, np.ndarray] | None] = [None] * len(parts)
    bar = tqdm(total=n, unit="step", desc=f"simulate {feeder.name}", disable=not progress)
    t0 = time.perf_counter()
    doc = feeder.data
    reruns = {"rerun_for_state": 0, "rerun_steps": 0}
    if scheduler:
        from distributed import Client, as_completed

        with Client(scheduler) as client:
            doc_f = client.scatter(doc, broadcast=True)
            futs = {client.submit(run_chunk, doc_f, pure=False, **inputs.part(s)): i
                    for i, s in enumerate(parts)}
            for fut in as_completed(futs):
                i = futs[fut]
                results[i] = fut.result()
                bar.update(parts[i].stop - parts[i].start)
            reruns = _carry_state(results, parts, inputs, lambda **kw: client.submit(
                run_chunk, doc_f, pure=False, **kw).result())
    else:
        nw = workers or os.cpu_count() or 1
        if nw <= 1 or len(parts) == 1:
            state = None
            for i, s in enumerate(parts):
                results[i] = r = run_chunk(doc, start=state, **inputs.part(s))
                state = _final_state(r)
                bar.update(s.stop - s.start)
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor
            from concurrent.futures import as_completed as done

            # fork is cheap (workers inherit the imports); spawn where threads of torch
            # or a Dask client live in this process, which fork does not carry safely
            threaded = "torch" in sys.modules or "distributed" in sys.modules
            ctx = mp.get_context("spawn" if threaded or sys.platform != "linux" else "fork")
            with ProcessPoolExecutor(max_workers=nw, mp_context=ctx) as pool:
                futs2 = {pool.submit(run_chunk, doc, **inputs.part(s)): i
                         for i, s in enumerate(parts)}
                for fut in done(futs2):
                    i = futs2[fut]
                    results[i] = fut.result()
                    bar.update(parts[i].stop - parts[i].start)
                reruns = _carry_state(results, parts, inputs, lambda **kw: pool.submit(
                    run_chunk, doc, **kw).result())
    bar.close()
    elapsed = time.perf_counter() - t0
    keys = [k for k in results[0] if not k.startswith("_")]  # type: ignore[index]
    merged = {k: np.concatenate([r[k] for r in results if r is not None]) for k in keys}
    meta = _metadata(feeder, inputs, n, elapsed, scheduler)
    meta["chunks"] = {"count": len(parts), "size": chunk_size, **reruns}
    meta.update(_operations(merged, meta))
    truth = Truth(metadata=meta, **merged)
    if write:
        write_truth(model_dir, truth)
    return truth


def _carry_state(results: list[dict[str, np.ndarray] | None], parts: list[slice],
                 inputs: YearInputs, call: Callable[..., dict[str, np.ndarray]]
                 ) -> dict[str, int]:
    """Re-run, in order, each chunk that did not start where the previous one ended.

    Returns:
        How many chunks were re-run and how many steps the re-runs solved.
    """
    reruns = steps = 0
    for i in range(1, len(parts)):
        prev, cur = results[i - 1], results[i]
        assert prev is not None and cur is not None
        if _same_state(prev, cur):
            continue
        redo = call(start=_final_state(prev),
                    until={"taps": cur["taps"], "capacitors": cur["capacitors"]},
                    **inputs.part(parts[i]))
        results[i] = _splice(cur, redo)
        reruns += 1
        steps += int(redo["voltages_pu"].shape[0])
    return {"rerun_for_state": reruns, "rerun_steps": steps}


def _operations(merged: dict[str, np.ndarray], meta: dict[str, Any]) -> dict[str, Any]:
    """Tap and capacitor operations within the period (the first step's settling excluded)."""
    taps, caps = merged["taps"], merged["capacitors"]
    per_reg = np.abs(np.diff(taps.astype(np.int64), axis=0)).sum(axis=0) if len(taps) > 1 \
        else np.zeros(taps.shape[1], dtype=np.int64)
    per_cap = (np.diff(caps.astype(np.int8), axis=0) != 0).sum(axis=0) if len(caps) > 1 \
        else np.zeros(caps.shape[1], dtype=np.int64)
    totals = {"tap_operations": int(per_reg.sum()), "capacitor_operations": int(per_cap.sum())}
    return {**totals, "operations": {
        **totals,
        "counting": "tap steps moved and capacitor switchings between consecutive steps",
        "per_regulator": dict(zip(meta["regulators"], per_reg.tolist(), strict=True)),
        "per_capacitor": dict(zip(meta["capacitors"], per_cap.tolist(), strict=True)),
    }}


def _metadata(feeder: Feeder, inputs: YearInputs, n: int, elapsed: float,
              scheduler: str | None) -> dict[str, Any]:
    from importlib.metadata import version

    import opendssdirect as dss

    profiles = inputs.profiles
    pf = _WORKER_PF.get(feeder.sha256)
    if pf is None:  # the elements' names: from the driver's own compile
        pf = _power_flow(feeder.data)
    return {
        "feeder": feeder.name,
        "feeder_sha256": feeder.sha256,
        "seed": profiles.config.seed,
        "sigma": profiles.config.sigma,
        "steps": n,
        "profiles": profiles.metadata(),
        "conditions": inputs.conditions.to_json(),
        "conditions_lab": inputs.conditions.is_lab,
        **inputs.info,
        "nodes": feeder.nodes,
        "loads": [ld.name for ld in feeder.loads],
        "pmu_currents": pmu_current_labels(feeder),
        "regulators": pf.regulator_names,
        "capacitors": pf.capacitor_names,
        "switches": pf.switch_names,
        "ders": pf.der_names,
        "opendss_tolerance": TOLERANCE,
        "opendss": dss.Basic.Version().splitlines()[0],
        "dsse_version": version("dsse"),
        "elapsed_s": round(elapsed, 3),
        "executor": "dask" if scheduler else "local",
    }


_OPTIONAL = ("source_pu", "taps", "capacitors", "switches", "der_p_kw", "der_q_kvar")


def write_truth(model_dir: str | Path, truth: Truth) -> Path:
    """Write a :class:`Truth` under ``model_dir/truth``."""
    d = Path(model_dir) / TRUTH_DIR
    d.mkdir(parents=True, exist_ok=True)
    np.save(d / "voltages.npy", truth.voltages_pu)
    np.save(d / "pmu_currents.npy", truth.pmu_currents_a)
    np.save(d / "load_p_kw.npy", truth.load_p_kw)
    np.save(d / "load_q_kvar.npy", truth.load_q_kvar)
    for name in _OPTIONAL:
        arr = getattr(truth, name)
        if arr is not None:
            np.save(d / f"{name}.npy", arr)
        elif (d / f"{name}.npy").exists():
            (d / f"{name}.npy").unlink()
    (d / "metadata.json").write_text(json.dumps(truth.metadata, indent=1))
    return d


WARMUP_STEPS = 96


def solve_steps(feeder: Feeder, steps: Sequence[int], config: ProfileConfig | None = None,
                conditions: Conditions | None = None) -> Truth:
    """Solve selected steps of the year on demand, in this process.

    Without controls each step is one power flow. With controls acting a step's taps and
    capacitor states depend on the history, which an on-demand solve does not have: each
    step is reached by a warm-up over the day before it (96 steps from the compiled
    state), an approximation of the stored year (``dsse simulate``'s truth is exact).
    """
    cond = conditions or Conditions.lab()
    inputs = year_inputs(feeder, cond, config)
    total = inputs.p_kw.shape[0]
    idx = np.asarray(steps, dtype=int)
    if (idx < 0).any() or (idx >= total).any():
        raise DsseError(f"step index out of range 0..{total - 1}")
    if cond.controls == "off":
        out = run_chunk(feeder.data, **inputs.part(idx))
    else:
        rows = []
        for s in idx:
            a = max(0, int(s) - WARMUP_STEPS)
            r = run_chunk(feeder.data, **inputs.part(slice(a, int(s) + 1)))
            rows.append({k: v[-1:] for k, v in r.items() if not k.startswith("_")})
        out = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    out = {k: v for k, v in out.items() if not k.startswith("_")}
    meta = _metadata(feeder, inputs, len(idx), 0.0, None)
    meta["steps_index"] = idx.tolist()
    if cond.controls != "off":
        meta["control_history"] = f"warm-up of {WARMUP_STEPS} steps from the compiled state"
    return Truth(metadata=meta, **out)


ProgressFn = Callable[[int], None]
