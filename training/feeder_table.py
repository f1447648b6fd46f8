"""The table of public OpenDSS test feeders that go through the pipeline.

For each feeder: import (nodes against OpenDSS's own ``YNodeOrder``, loads, transformers,
regulators, capacitors, switches, loops), a simulated day with its controls, and a
noiseless scenario-1 snapshot of the simulated step whose taps are farthest from neutral
estimated by WLS against the power-flow truth. The day runs under field conditions
(:meth:`training.conditions.Conditions.field`: controls acting, source moving, PV).
``dsse feeder-table`` writes the rows as JSON and as the Markdown table the README shows.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import networkx as nx
import numpy as np

from grid.feeder import Feeder

# (name, entry file under shared/feeders, the PMU bus beside the source; None: mid-feeder)
KNOWN_FEEDERS: tuple[tuple[str, str, str | None], ...] = (
    ("ieee13", "opendss-test-cases/IEEETestCases/13Bus/IEEE13Nodeckt.dss", "671"),
    ("ieee34", "opendss-test-cases/IEEETestCases/34Bus/ieee34Mod1.dss", "834"),
    ("ieee37", "opendss-test-cases/IEEETestCases/37Bus/ieee37.dss", "709"),
    ("ieee123", "ieee123-reference/IEEE123Master.dss", "60"),
    ("lv", "opendss-test-cases/IEEETestCases/LVTestCase/Master.dss", "387"),
    ("ckt5", "opendss-test-cases/EPRITestCircuits/ckt5/Master_ckt5.dss", None),
    ("ckt24", "opendss-test-cases/EPRITestCircuits/ckt24/master_ckt24.dss", None),
    ("ieee8500", "opendss-test-cases/IEEETestCases/8500-Node/Master.dss", None),
)


@dataclass
class FeederRow:
    """One feeder's figures."""

    name: str
    nodes: int
    opendss_nodes: int
    buses: int
    loads: int
    ders: int
    transformers: int
    regulators: int
    capacitors: int
    switches: int
    loops: int
    pmu_buses: list[str]
    import_s: float
    simulate_s: float
    steps: int
    tap_operations: int | None
    capacitor_operations: int | None
    wls_step: int
    wls_max_dvm_pu: float
    wls_max_dva_deg: float
    wls_ms: float
    error: str | None = None


def middle_bus(feeder: Feeder) -> str:
    """The bus halfway (in hops) from the source to the farthest bus."""
    g = nx.Graph([(a, b) for a, b, _ in feeder.bus_edges()])
    far = nx.single_source_shortest_path(g, feeder.source_bus)
    path = max(far.values(), key=len)
    return path[len(path) // 2]


def feeder_row(name: str, entry: Path, mid: str | None, out_dir: Path, steps: int) -> FeederRow:
    """Import, simulate and check one feeder (its model folder goes to ``out_dir/name``)."""
    from grid.measurements import load_scenario, make_plan
    from grid.wls import estimate_wls
    from training.conditions import Conditions
    from training.opendss import import_feeder, write_feeder
    from training.simulate import simulate
    from training.snapshots import truth_states

    t0 = time.perf_counter()
    pmus = ["sourcebus"]
    doc = import_feeder(entry, pmus, name=name)
    if mid is None:
        mid = middle_bus(Feeder(doc))
    doc = import_feeder(entry, ["sourcebus", mid], name=name)
    import_s = time.perf_counter() - t0
    folder = out_dir / name
    write_feeder(doc, folder)
    f = Feeder(doc)
    t0 = time.perf_counter()
    truth = simulate(folder, snapshots=steps, workers=1, progress=False,
                     conditions=Conditions.field())
    simulate_s = time.perf_counter() - t0
    meta = truth.metadata
    taps = getattr(truth, "taps", None)
    k = int(np.argmax(np.abs(np.asarray(taps)).sum(axis=1))) if taps is not None and \
        np.asarray(taps).size else 0
    plan = make_plan(f, load_scenario("1"))
    sl = slice(k, k + 1)
    vals, sig = plan.sample(truth.voltages_pu[sl], truth.pmu_currents_a[sl], truth.load_p_kw[sl],
                            truth.load_q_kvar[sl], None, states=truth_states(truth, sl))
    ms = plan.to_measurements(vals[0], sig[0])
    big = f.n_nodes > 3000
    t0 = time.perf_counter()
    est = estimate_wls(f, ms, covariance=not big)
    wls_ms = (time.perf_counter() - t0) * 1e3
    v = np.asarray(truth.voltages_pu[k])
    g = nx.Graph([(a, b) for a, b, _ in f.bus_edges()])
    return FeederRow(
        name=name, nodes=f.n_nodes, opendss_nodes=int(doc["opendss"]["ynode_count"]),
        buses=len(f.buses), loads=sum(not ld.is_der for ld in f.loads),
        ders=sum(ld.is_der for ld in f.loads),
        transformers=sum(b.kind == "transformer" for b in f.branches),
        regulators=len(f.regulators), capacitors=len(f.capacitors), switches=len(f.switches),
        loops=len(nx.cycle_basis(g)), pmu_buses=[p.bus for p in f.pmus],
        import_s=round(import_s, 2), simulate_s=round(simulate_s, 2), steps=truth.steps,
        tap_operations=meta.get("tap_operations"),
        capacitor_operations=meta.get("capacitor_operations"), wls_step=k,
        wls_max_dvm_pu=float(np.abs(np.abs(est.v_pu) - np.abs(v)).max()),
        wls_max_dva_deg=float(np.abs(np.degrees(np.angle(est.v_pu * np.conj(v)))).max()),
        wls_ms=round(wls_ms, 1),
    )


def markdown(rows: list[FeederRow]) -> str:
    """The rows as the README's Markdown table."""
    head = ("| feeder | nodes (OpenDSS) | buses | loads | DERs | transformers | regulators | "
            "capacitors | switches | loops | PMU buses | import s | simulate s (steps) | "
            "tap / capacitor operations | WLS max \\|ΔV\\| p.u. | WLS max Δθ ° |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n")
    lines = []
    for r in rows:
        if r.error:
            lines.append(f"| {r.name} | {r.error} |" + " |" * 14)
            continue
        ops = (f"{r.tap_operations} / {r.capacitor_operations}"
               if r.tap_operations is not None else "–")
        lines.append(
            f"| {r.name} | {r.nodes:,} ({r.opendss_nodes:,}) | {r.buses:,} | {r.loads:,} | "
            f"{r.ders} | {r.transformers:,} | {r.regulators} | {r.capacitors} | {r.switches} | "
            f"{r.loops} | {', '.join(r.pmu_buses)} | {r.import_s:.1f} | "
            f"{r.simulate_s:.1f} ({r.steps}) | {ops} | {r.wls_max_dvm_pu:.1e} | "
            f"{r.wls_max_dva_deg:.1e} |")
    return head + "\n".join(lines) + "\n"


def feeder_table(shared_feeders: Path, out_dir: Path, steps: int = 96,
                 only: list[str] | None = None, progress: bool = True) -> list[FeederRow]:
    """Run every known feeder found under ``shared_feeders``; returns their rows."""
    from tqdm import tqdm

    todo = [(n, e, m) for n, e, m in KNOWN_FEEDERS
            if (shared_feeders / e).is_file() and (not only or n in only)]
    from grid.errors import DsseError

    rows = []
    for name, entry, mid in tqdm(todo, desc="feeders", disable=not progress):
        try:
            rows.append(feeder_row(name, shared_feeders / entry, mid, out_dir, steps))
        except DsseError as exc:  # the table says what stops a feeder
            rows.append(FeederRow(name, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, [], 0.0, 0.0, 0, None,
                                  None, -1, float("nan"), float("nan"), 0.0, error=str(exc)))
    return rows


def write_table(rows: list[FeederRow], path: Path) -> None:
    """Write ``path`` (.md) and the same rows as JSON beside it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(markdown(rows))
    path.with_suffix(".json").write_text(json.dumps([asdict(r) for r in rows], indent=1))


def rows_json(rows: list[FeederRow]) -> list[dict[str, Any]]:
    """The rows as JSON-ready dicts."""
    return [asdict(r) for r in rows]
