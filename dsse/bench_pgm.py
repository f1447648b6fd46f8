"""``dsse bench --only pgm``: our WLS beside power-grid-model's state estimator.

Both estimate the same generated all-three-phase radial feeder
(:mod:`training.synthetic`: 121 buses, 363 nodes, 237 single-phase loads, PMUs with
voltage and current phasors at the source and a middle bus) from the same scenario-1
measurements of one OpenDSS power flow. power-grid-model's asymmetric model is built
from our ``feeder.json``: a node per bus, an ``asym_line`` per line (its 3x3 series
impedance inverted from the branch's primitive admittance), the source, one
``asym_load`` per loaded bus. Its state-estimation input carries what our plan samples:

* ``asym_voltage_sensor`` per PMU bus, with angles (one ``u_sigma`` per sensor: the mean
  of the three phases' sigmas; power-grid-model weighs a phasor's two rectangular parts
  alike, as our rows along and across the phasor do when ``sigma_va = sigma_vm``, which
  scenario 1's 1 % / 0.01 rad gives);
* ``asym_current_sensor`` per PMU branch (global angles, the PMU-side terminal; one
  ``i_sigma`` per sensor: the phases' mean);
* ``asym_power_sensor`` per loaded bus at its load, per phase: the load's pseudo
  measurement and sigma, a phase without a load 0 W with the zero-injection sigma
  (power-grid-model has no exact constraint there; our WLS eliminates it);
* nothing at zero-injection buses: a node without appliances injects nothing in
  power-grid-model.

Figures, measured in the same run, BLAS and power-grid-model on one thread, each the
median over ``ROUNDS`` interleaved rounds of a round's median of ``REPEATS`` estimates of
one noisy snapshot (ours given it as the service parses it): ``pgm_wls_ms`` (ours
through the public :func:`grid.wls.estimate_wls`, default options: sigmas, chi-square,
bad-data test),
``pgm_wls_nocov_ms`` (ours without covariance), ``pgm_nr_ms`` and ``pgm_il_ms``
(power-grid-model Newton-Raphson and iterative linear, the calculation with node results
only, their conversion to our node order not timed), their ratios,
and accuracy against the OpenDSS truth: the max |V| error (p.u.) of each on the noiseless
snapshot, and the mean over ``NOISY`` noisy snapshots of each snapshot's max |V| error
(also of ours and Newton-Raphson on the snapshots without their current phasors);
``pgm_noisy_mean_max_diff_vs_wls_pu``: the mean of each noisy snapshot's max |V|
difference between power-grid-model's estimate and ours, and the same for Newton-Raphson
on the snapshots without their current phasors (the two then solve the same problem;
with current sensors power-grid-model's estimate departs from the weighted least squares
ours solves).
"""

from __future__ import annotations

import statistics
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dsse.bench import bench, parsed
from grid.errors import DsseError, FeederError
from grid.feeder import PHASES, S_BASE_VA, Feeder
from grid.measurements import Measurement
from grid.util import median_ms

REPEATS = 200
ROUNDS = 3
NOISY = 100
TOLERANCE_PU = 1e-8  # both estimators stop when no voltage moves more than this
MAX_ITERATIONS = 30
_SHUNT_RTOL = 1e-9  # a line's shunt admittance against its series one: none expected


@dataclass
class PgmFeeder:
    """A feeder as power-grid-model's asymmetric input, with our names for its ids.

    Attributes:
        input: the input dataset without sensors (component -> structured array).
        node_id: bus name -> power-grid-model node id.
        line_id: branch name -> line id.
        load_id: bus name -> id of the bus's ``asym_load``.
        next_id: the first id free for sensors.
    """

    input: dict[Any, np.ndarray]
    node_id: dict[str, int]
    line_id: dict[str, int]
    load_id: dict[str, int]
    next_id: int


def _phase_order(feeder: Feeder, nodes: tuple[int, ...], where: str) -> list[int]:
    """Positions of a three-phase terminal's nodes in a, b, c order."""
    phases = [feeder.node_phase[n] for n in nodes]
    if sorted(phases) != list(PHASES):
        raise FeederError(f"{where}: power-grid-model's asymmetric model here needs three-"
                          f"phase terminals, got phases {''.join(phases) or 'none'}")
    return [phases.index(p) for p in PHASES]


def pgm_feeder(feeder: Feeder, source_pu: float = 1.0) -> PgmFeeder:
    """power-grid-model's asymmetric model of a feeder of three-phase buses and lines.

    Raises:
        FeederError: an element the conversion does not model (a transformer, a bus or
            line of fewer than three phases, a delta or multi-phase load, a line with
            shunt admittance), named.
    """
    from power_grid_model import ComponentType, DatasetType, LoadGenType, initialize_array

    problems = [f"{br.name} is a {br.kind}" for br in feeder.branches if br.kind != "line"]
    problems += [f"bus {b} has phases {''.join(feeder.node_phase[n] for n in ns)}"
                 for b, ns in feeder.bus_nodes.items() if len(ns) != 3]
    problems += [f"Load.{ld.name} is not a single-phase wye load" for ld in feeder.loads
                 if ld.is_der or ld.conn != "wye" or len(ld.nodes) != 1]
    problems += [f"{s.name} is a shunt" for s in feeder.shunts]
    if problems:
        raise FeederError(f"{feeder.name}: cannot be modelled for power-grid-model: "
                          + "; ".join(problems[:5]))
    buses = list(feeder.bus_nodes)
    node_id = {b: k for k, b in enumerate(buses)}
    nodes = initialize_array(DatasetType.input, ComponentType.node, len(buses))
    nodes["id"] = list(node_id.values())
    nodes["u_rated"] = [feeder.v_base_v[feeder.bus_nodes[b][0]] * np.sqrt(3.0) for b in buses]
    next_id = len(buses)

    lines = initialize_array(DatasetType.input, ComponentType.asym_line, len(feeder.branches))
    line_id: dict[str, int] = {}
    for k, br in enumerate(feeder.branches):
        o1 = _phase_order(feeder, br.nodes1, br.name)
        o2 = _phase_order(feeder, br.nodes2, br.name)
        y = np.asarray(br.yprim_s)
        y11, y12 = y[:3, :3][np.ix_(o1, o1)], y[:3, 3:][np.ix_(o1, o2)]
        if np.abs(y11 + y12).max() > _SHUNT_RTOL * np.abs(y12).max():
            raise FeederError(f"{feeder.name}: {br.name} has shunt admittance; the conversion "
                              "to power-grid-model models series impedance only")
        z = np.linalg.inv(-y12)
        line_id[br.name] = next_id
        row = lines[k]
        row["id"], row["from_node"], row["to_node"] = next_id, node_id[br.bus1], node_id[br.bus2]
        row["from_status"] = row["to_status"] = 1
        for i, a in enumerate(PHASES):
            for j, b in enumerate(PHASES[:i + 1]):
                row[f"r_{a}{b}"] = z[i, j].real
                row[f"x_{a}{b}"] = z[i, j].imag
                row[f"c_{a}{b}"] = 0.0
        row["i_n"] = 1000.0
        next_id += 1

    source = initialize_array(DatasetType.input, ComponentType.source, 1)
    source["id"], source["node"], source["status"] = next_id, node_id[feeder.source_bus], 1
    source["u_ref"], source["u_ref_angle"], source["sk"] = source_pu, 0.0, 1e15
    next_id += 1

    by_bus: dict[str, list[tuple[int, float, float]]] = {}
    for ld in feeder.loads:
        ph = PHASES.index(feeder.node_phase[ld.nodes[0]])
        by_bus.setdefault(ld.bus, []).append((ph, ld.kw * 1e3, ld.kvar * 1e3))
    loads = initialize_array(DatasetType.input, ComponentType.asym_load, len(by_bus))
    load_id: dict[str, int] = {}
    for k, (bus, items) in enumerate(by_bus.items()):
        p, q = np.zeros(3), np.zeros(3)
        for ph, pw, qw in items:
            p[ph] += pw
            q[ph] += qw
        load_id[bus] = next_id
        loads[k]["id"], loads[k]["node"], loads[k]["status"] = next_id, node_id[bus], 1
        loads[k]["type"] = LoadGenType.const_power
        loads[k]["p_specified"], loads[k]["q_specified"] = p, q
        next_id += 1
    data = {ComponentType.node: nodes, ComponentType.asym_line: lines,
            ComponentType.source: source, ComponentType.asym_load: loads}
    return PgmFeeder(input=data, node_id=node_id, line_id=line_id, load_id=load_id,
                     next_id=next_id)


def pgm_sensors(feeder: Feeder, pf: PgmFeeder, measurements: Sequence[Measurement],
                zero_sigma_w: float | None = None) -> dict[Any, np.ndarray]:
    """power-grid-model sensors carrying one snapshot's measurements.

    Args:
        feeder: the feeder.
        pf: its power-grid-model model (:func:`pgm_feeder`).
        measurements: the snapshot (voltage and current phasors, load powers; zero
            injections and discrete states are read for their sigma only).
        zero_sigma_w: sigma (W, var) of the 0 measured on a loaded bus's phase without a
            load; the snapshot's zero-injection sigma (p.u. of 1 MVA) when None.

    Raises:
        FeederError: a measurement kind the conversion does not carry.
    """
    from power_grid_model import (
        AngleMeasurementType,
        ComponentType,
        DatasetType,
        MeasuredTerminalType,
        initialize_array,
    )

    volts: dict[str, dict[int, tuple[float, float, float]]] = {}
    currents: dict[tuple[str, str], dict[int, tuple[float, float, float, float]]] = {}
    powers: dict[str, dict[int, tuple[float, float, float, float]]] = {}
    zi_sigma = []
    loads = {ld.name: ld for ld in feeder.loads}
    for m in measurements:
        if m.kind == "voltage_phasor":
            ph = PHASES.index(m.phase or "")
            vb = feeder.v_base_v[m.nodes[0]]
            volts.setdefault(m.bus, {})[ph] = (m.values[0] * vb, np.radians(m.values[1]),
                                               m.sigmas[0] * vb)
        elif m.kind == "current_phasor":
            ph = PHASES.index(m.phase or "")
            currents.setdefault((m.bus, m.element or ""), {})[ph] = (
                m.values[0], np.radians(m.values[1]), m.sigmas[0], np.radians(m.sigmas[1]))
        elif m.kind == "power":
            ld = loads[m.element or ""]
            ph = PHASES.index(feeder.node_phase[ld.nodes[0]])
            powers.setdefault(ld.bus, {})[ph] = (m.values[0] * 1e3, m.values[1] * 1e3,
                                                 m.sigmas[0] * 1e3, m.sigmas[1] * 1e3)
        elif m.kind == "zero_injection":
            zi_sigma.append(m.sigmas[0] * S_BASE_VA)
        elif m.kind not in ("tap_position", "capacitor_state", "switch_state"):
            raise FeederError(f"measurement {m.id}: a {m.kind} measurement is not carried to "
                              "power-grid-model")
    zs = zero_sigma_w if zero_sigma_w is not None else (
        float(np.mean(zi_sigma)) if zi_sigma else 1e-5 / 3 * S_BASE_VA)
    nid = pf.next_id
    vs = initialize_array(DatasetType.input, ComponentType.asym_voltage_sensor, len(volts))
    for k, (bus, ph) in enumerate(volts.items()):
        if len(ph) != 3:
            raise FeederError(f"PMU at {bus}: power-grid-model's asymmetric voltage sensor "
                              "needs all three phases")
        vs[k]["id"], vs[k]["measured_object"] = nid, pf.node_id[bus]
        vs[k]["u_measured"] = [ph[i][0] for i in range(3)]
        vs[k]["u_angle_measured"] = [ph[i][1] for i in range(3)]
        vs[k]["u_sigma"] = float(np.mean([ph[i][2] for i in range(3)]))
        nid += 1
    cs = initialize_array(DatasetType.input, ComponentType.asym_current_sensor, len(currents))
    for k, ((bus, element), ph) in enumerate(currents.items()):
        br = feeder.branch(element)
        cs[k]["id"], cs[k]["measured_object"] = nid, pf.line_id[br.name]
        cs[k]["measured_terminal_type"] = (MeasuredTerminalType.branch_from if br.bus1 == bus
                                           else MeasuredTerminalType.branch_to)
        cs[k]["angle_measurement_type"] = AngleMeasurementType.global_angle
        cs[k]["i_measured"] = [ph[i][0] for i in range(3)]
        cs[k]["i_angle_measured"] = [ph[i][1] for i in range(3)]
        cs[k]["i_sigma"] = float(np.mean([ph[i][2] for i in range(3)]))
        cs[k]["i_angle_sigma"] = float(np.mean([ph[i][3] for i in range(3)]))
        nid += 1
    ps = initialize_array(DatasetType.input, ComponentType.asym_power_sensor, len(powers))
    for k, (bus, ph) in enumerate(powers.items()):
        ps[k]["id"], ps[k]["measured_object"] = nid, pf.load_id[bus]
        ps[k]["measured_terminal_type"] = MeasuredTerminalType.load
        zero = (0.0, 0.0, zs, zs)
        vals = [ph.get(i, zero) for i in range(3)]
        ps[k]["p_measured"] = [v[0] for v in vals]
        ps[k]["q_measured"] = [v[1] for v in vals]
        ps[k]["p_sigma"] = [v[2] for v in vals]
        ps[k]["q_sigma"] = [v[3] for v in vals]
        nid += 1
    return {ComponentType.asym_voltage_sensor: vs, ComponentType.asym_current_sensor: cs,
            ComponentType.asym_power_sensor: ps}


def pgm_voltages(feeder: Feeder, pf: PgmFeeder, node_output: np.ndarray) -> np.ndarray:
    """Complex node voltages (p.u., feeder node order) from power-grid-model's node output.

    ``node_output`` is one scenario's ``node`` array (asymmetric: ``u_pu`` and ``u_angle``
    per phase).
    """
    v = np.zeros(feeder.n_nodes, dtype=complex)
    row = {int(i): k for k, i in enumerate(node_output["id"])}
    for bus, nodes in feeder.bus_nodes.items():
        r = node_output[row[pf.node_id[bus]]]
        for n in nodes:
            ph = PHASES.index(feeder.node_phase[n])
            v[n] = r["u_pu"][ph] * np.exp(1j * r["u_angle"][ph])
    return v


def _max_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max())


@bench("pgm", opt_in=True)
def bench_pgm(model_dir: Path) -> dict[str, Any]:
    """Our WLS against power-grid-model on the generated 121-bus three-phase feeder."""
    try:
        from power_grid_model import CalculationMethod, ComponentType, PowerGridModel
    except ModuleNotFoundError as exc:
        raise DsseError("bench group pgm needs power-grid-model, the bench extra: pip install "
                        "-e '.[bench]' (make install installs it)") from exc
    import opendssdirect as dss
    from threadpoolctl import threadpool_limits

    from grid.measurements import load_scenario, make_plan
    from grid.wls import estimate_wls
    from training.opendss import PowerFlow
    from training.simulate import TOLERANCE
    from training.synthetic import import_synthetic_feeder

    with tempfile.TemporaryDirectory(prefix="dsse-pgm-") as tmp:
        feeder = import_synthetic_feeder(Path(tmp))
        pflow = PowerFlow(feeder)
        dss.Text.Command(f"Set Tolerance={TOLERANCE}")  # Y V = I to about this
        pflow.solve()
        plan = make_plan(feeder, load_scenario("1"))
        truth, vals, sig = pflow.sample(plan, None)
        rng = np.random.default_rng(12)
        noisy = [pflow.sample(plan, rng)[1:] for _ in range(NOISY)]
    exact = parsed(plan.to_measurements(vals, sig))
    pf = pgm_feeder(feeder)
    out_types = {ComponentType.node: None}

    def pgm_run(model: PowerGridModel, method: Any) -> dict[Any, np.ndarray]:
        return model.calculate_state_estimation(
            symmetric=False, calculation_method=method, error_tolerance=TOLERANCE_PU,
            max_iterations=MAX_ITERATIONS, threading=-1, output_component_types=out_types)

    def pgm_estimate(model: PowerGridModel, method: Any) -> np.ndarray:
        return pgm_voltages(feeder, pf, pgm_run(model, method)[ComponentType.node])

    def model_of(ms: Sequence[Measurement]) -> PowerGridModel:
        return PowerGridModel({**pf.input, **pgm_sensors(feeder, pf, ms)})

    methods = {"nr": CalculationMethod.newton_raphson, "il": CalculationMethod.iterative_linear}
    noiseless: dict[str, float] = {}
    mean_max: dict[str, float] = {}
    times: dict[str, list[float]] = {"wls": [], "wls_nocov": [], "nr": [], "il": []}
    with threadpool_limits(1):
        noiseless["wls"] = _max_err(estimate_wls(feeder, exact).v_pu, truth)
        exact_model = model_of(exact)
        for key, method in methods.items():
            noiseless[key] = _max_err(pgm_estimate(exact_model, method), truth)
        errs: dict[str, list[float]] = {
            k: [] for k in ("wls", *methods, "wls_without_currents", "nr_without_currents")}
        diffs: dict[str, list[float]] = {k: [] for k in (*methods, "nr_without_currents")}
        for v_k, s_k in noisy:
            ms = parsed(plan.to_measurements(v_k, s_k), exact.layout)
            ours = estimate_wls(feeder, ms).v_pu
            errs["wls"].append(_max_err(ours, truth))
            model = model_of(ms)
            for key, method in methods.items():
                theirs = pgm_estimate(model, method)
                errs[key].append(_max_err(theirs, truth))
                diffs[key].append(_max_err(theirs, ours))
            # the same snapshot without its current phasors: where the two differ
            bare = parsed([m for m in ms if m.kind != "current_phasor"])
            ours_bare = estimate_wls(feeder, bare).v_pu
            theirs_bare = pgm_estimate(model_of(bare), methods["nr"])
            errs["wls_without_currents"].append(_max_err(ours_bare, truth))
            errs["nr_without_currents"].append(_max_err(theirs_bare, truth))
            diffs["nr_without_currents"].append(_max_err(theirs_bare, ours_bare))
        mean_max = {k: float(np.mean(e)) for k, e in errs.items()}
        one = parsed(plan.to_measurements(*noisy[0]), exact.layout)
        model = model_of(one)
        for _ in range(ROUNDS):  # interleaved, so a busy spell of the host hits all four
            times["wls"].append(median_ms(lambda: estimate_wls(feeder, one), REPEATS))
            times["wls_nocov"].append(median_ms(
                lambda: estimate_wls(feeder, one, covariance=False), REPEATS))
            for key, method in methods.items():
                times[key].append(median_ms(lambda m=method: pgm_run(model, m), REPEATS))
    ms_ = {k: statistics.median(v) for k, v in times.items()}
    return {
        "pgm_feeder": {"name": feeder.name, "buses": len(feeder.bus_nodes),
                       "nodes": feeder.n_nodes, "loads": len(feeder.loads),
                       "zero_injection_buses": len(feeder.zero_injection_buses),
                       "pmu_buses": [p.bus for p in feeder.pmus]},
        "pgm_nodes": feeder.n_nodes,
        "pgm_wls_ms": round(ms_["wls"], 3),
        "pgm_wls_nocov_ms": round(ms_["wls_nocov"], 3),
        "pgm_nr_ms": round(ms_["nr"], 3),
        "pgm_il_ms": round(ms_["il"], 3),
        "pgm_wls_vs_nr_ratio": round(ms_["wls"] / ms_["nr"], 2),
        "pgm_wls_vs_il_ratio": round(ms_["wls"] / ms_["il"], 2),
        "pgm_noiseless_max_err_pu": {k: float(f"{v:.3g}") for k, v in noiseless.items()},
        "pgm_noisy_mean_max_err_pu": {k: round(v, 6) for k, v in mean_max.items()},
        "pgm_noisy_mean_max_diff_vs_wls_pu": {k: float(f"{np.mean(v):.3g}")
                                              for k, v in diffs.items()},
        "pgm_noisy_snapshots": NOISY,
        "pgm_current_sensors": "asym_current_sensor (global angle)",
    }
