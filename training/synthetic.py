"""A generated all-three-phase radial feeder, written as OpenDSS by our own code.

The feeder is deliberately plain so that other tools' three-phase models reproduce
OpenDSS's power flow exactly: one stiff Vsource, three-phase lines of one 3x3 impedance
matrix (no shunt capacitance), single-phase wye constant-power loads (their voltage band
widened so they never turn into impedances), no transformers, regulators, capacitors or
switches. Layout and loads come from a seed, so the same arguments give the same file.

The bench compares our WLS with power-grid-model's estimator on it
(:mod:`dsse.bench_pgm`), and the ms-against-nodes table times it beside the public
feeders.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import networkx as nx
import numpy as np

from grid.errors import FeederError
from grid.feeder import Feeder

SOURCE_BUS = "sourcebus"
BASE_KV_LL = 12.47
# IEEE 13-node configuration 601 (ohm per mile, Kron-reduced to three wires)
R_OHM_PER_MI = ((0.3465, 0.1560, 0.1580), (0.1560, 0.3375, 0.1535), (0.1580, 0.1535, 0.3414))
X_OHM_PER_MI = ((1.0179, 0.5017, 0.4236), (0.5017, 1.0478, 0.3849), (0.4236, 0.3849, 1.0348))


@dataclass(frozen=True)
class SyntheticFeeder:
    """The OpenDSS text of a generated feeder and the buses its PMUs sit on.

    Attributes:
        dss: the OpenDSS script (one file).
        pmu_buses: the source bus and the bus halfway (in hops) to the farthest bus.
        n_buses: buses, the source bus included.
        n_loads: single-phase loads.
    """

    dss: str
    pmu_buses: tuple[str, str]
    n_buses: int
    n_loads: int


def _matrix(rows: tuple[tuple[float, ...], ...]) -> str:
    return "[" + " | ".join(" ".join(f"{x:g}" for x in r[:k + 1])
                            for k, r in enumerate(rows)) + "]"


def synthetic_feeder(n_buses: int = 121, n_loads: int = 237, seed: int = 121,
                     load_kw: tuple[float, float] = (7.0, 35.0)) -> SyntheticFeeder:
    """Generate a radial feeder of three-phase buses and single-phase loads.

    Each bus ``b1`` .. ``b{n_buses-1}`` hangs from one of the six buses made before it
    (the source bus among them at first), so the tree has a long trunk and short
    laterals. The loads take ``n_loads`` distinct (bus, phase) places drawn at random,
    so every phase of a bus carries at most one load and a few buses carry none (they
    are zero-injection buses); every leaf bus carries a load on each of its phases.

    Args:
        n_buses: buses, the source bus included.
        n_loads: single-phase loads, at most three per bus.
        seed: layout and load seed.
        load_kw: range of each load's kW (power factor 0.90-0.98 lagging).

    Raises:
        FeederError: more loads than the buses' phases can carry, or fewer than two buses.
    """
    if n_buses < 2 or not 0 <= n_loads <= 3 * (n_buses - 1):
        raise FeederError(f"a synthetic feeder of {n_buses} buses cannot carry {n_loads} "
                          "single-phase loads (at most three per bus besides the source)")
    rng = np.random.default_rng(seed)
    names = [SOURCE_BUS] + [f"b{k}" for k in range(1, n_buses)]
    lines = [
        "Clear",
        "Set DefaultBaseFrequency=60",
        f"New Circuit.synth{n_buses} basekv={BASE_KV_LL} pu=1.0 angle=0 phases=3 "
        f"bus1={SOURCE_BUS} MVAsc3=2000000 MVAsc1=2000000",
        f"New LineCode.cfg601 nphases=3 units=mi rmatrix={_matrix(R_OHM_PER_MI)} "
        f"xmatrix={_matrix(X_OHM_PER_MI)} cmatrix=[0 | 0 0 | 0 0 0]",
    ]
    g = nx.Graph()
    for k in range(1, n_buses):
        parent = int(rng.integers(max(0, k - 6), k))
        g.add_edge(names[parent], names[k])
        lines.append(f"New Line.l{k} phases=3 bus1={names[parent]} bus2={names[k]} "
                     f"linecode=cfg601 length={rng.uniform(0.1, 0.4):.4f} units=mi")
    # every leaf carries a load on each phase, so every line carries current on all
    # three (a PMU reads no phase that only noise makes); the rest go anywhere
    leaves = [k for k in range(1, n_buses) if g.degree(names[k]) == 1]
    fixed = [3 * (k - 1) + ph for k in leaves for ph in range(3)]
    if len(fixed) > n_loads:
        raise FeederError(f"a synthetic feeder of {n_buses} buses has {len(leaves)} leaf "
                          f"buses, which need {len(fixed)} loads; {n_loads} asked")
    free = np.setdiff1d(np.arange(3 * (n_buses - 1)), fixed)
    slots = np.concatenate([fixed, rng.choice(free, size=n_loads - len(fixed), replace=False)])
    kv_ln = BASE_KV_LL / np.sqrt(3.0)
    for j, slot in enumerate(sorted(int(s) for s in slots)):
        bus, phase = names[1 + slot // 3], 1 + slot % 3
        kw = rng.uniform(*load_kw)
        kvar = kw * np.tan(np.arccos(rng.uniform(0.90, 0.98)))
        lines.append(f"New Load.ld{j + 1} bus1={bus}.{phase} phases=1 conn=wye model=1 "
                     f"kv={kv_ln:.6f} kw={kw:.3f} kvar={kvar:.3f} vminpu=0.7 vmaxpu=1.3")
    lines += [f"Set VoltageBases=[{BASE_KV_LL}]", "CalcVoltageBases", "Solve"]
    far = nx.single_source_shortest_path(g, SOURCE_BUS)
    path = max(far.values(), key=len)
    return SyntheticFeeder(dss="\n".join(lines) + "\n", n_buses=n_buses, n_loads=n_loads,
                           pmu_buses=(SOURCE_BUS, path[len(path) // 2]))


def write_synthetic_feeder(folder: str | Path, n_buses: int = 121, n_loads: int = 237,
                           seed: int = 121) -> Path:
    """Write a generated feeder's ``master.dss`` into ``folder``; returns the file."""
    syn = synthetic_feeder(n_buses=n_buses, n_loads=n_loads, seed=seed)
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    p = out / "master.dss"
    p.write_text(syn.dss)
    return p


def import_synthetic_feeder(model_dir: str | Path, n_buses: int = 121, n_loads: int = 237,
                            seed: int = 121) -> Feeder:
    """Generate a feeder, import it with PMUs at its source and middle buses, write it.

    ``model_dir`` gets ``source/master.dss`` and ``feeder.json`` (a model folder that
    ``dsse simulate`` and the estimators take like any other).
    """
    from training.opendss import import_feeder, write_feeder

    syn = synthetic_feeder(n_buses=n_buses, n_loads=n_loads, seed=seed)
    src = Path(model_dir) / "source"
    src.mkdir(parents=True, exist_ok=True)
    entry = src / "master.dss"
    entry.write_text(syn.dss)
    doc = import_feeder(entry, list(syn.pmu_buses), name=f"synthetic{n_buses}")
    write_feeder(doc, model_dir)
    return Feeder(doc)
