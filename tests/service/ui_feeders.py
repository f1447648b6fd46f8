"""A large synthetic feeder document for the operator's page (render time, layout).

``synthetic_feeder`` writes a valid ``feeder.json`` of a random radial feeder of ``n``
buses: a three-phase trunk and single-phase laterals, each branch a plain series
impedance (its Ybus is their sum), loads on the leaves, a PMU at the source. It is
made for drawing, not for physics: the voltages the page shows come from an estimate
built from it (:func:`synthetic_estimate`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from grid.feeder import FORMAT

PHASES = ("a", "b", "c")


def synthetic_feeder(n: int = 5000, seed: int = 3, coordinates: str = "all") -> dict[str, Any]:
    """A feeder document of ``n`` buses.

    Args:
        n: number of buses.
        seed: random seed.
        coordinates: ``all`` (every bus has x/y), ``some`` (one bus in ten has none) or
            ``none``.
    """
    rng = np.random.default_rng(seed)
    names = ["src"] + [f"b{k}" for k in range(1, n)]
    phases: list[tuple[str, ...]] = [PHASES]
    parent = [-1]
    xy = [(0.0, 0.0)]
    heading = [0.0]
    trunk = max(int(n * 0.35), 1)  # 5,000 buses: some 8,500 nodes, as IEEE 8500's
    for k in range(1, n):
        if k < trunk:  # the three-phase trunk: a random tree of its own
            p = int(rng.integers(max(0, k - 40), k))
            ph = PHASES
        else:  # single-phase laterals off any bus
            p = int(rng.integers(0, k))
            ph = (phases[p][int(rng.integers(0, len(phases[p])))],)
        parent.append(p)
        phases.append(ph)
        h = heading[p] + float(rng.normal(0.0, 0.6))
        heading.append(h)
        step = float(rng.uniform(20.0, 60.0))
        xy.append((xy[p][0] + step * math.cos(h), xy[p][1] + step * math.sin(h)))
    nodes = [f"{b}.{ph}" for b, phs in zip(names, phases, strict=True) for ph in phs]
    index = {nd: i for i, nd in enumerate(nodes)}
    rows: list[int] = []
    cols: list[int] = []
    g: list[float] = []
    b: list[float] = []
    branches = []
    children = [0] * n
    for k in range(1, n):
        p = parent[k]
        children[p] += 1
        ph = phases[k]
        n1 = [index[f"{names[p]}.{x}"] for x in ph]
        n2 = [index[f"{names[k]}.{x}"] for x in ph]
        km = math.dist(xy[k], xy[p]) / 1000.0
        y = 1.0 / complex(0.3 * km, 0.6 * km)
        m = len(ph)
        prim = np.zeros((2 * m, 2 * m), dtype=complex)
        for i in range(m):
            prim[i, i] = prim[m + i, m + i] = y
            prim[i, m + i] = prim[m + i, i] = -y
        branches.append({"name": f"Line.l{k}", "kind": "line", "bus1": names[p],
                         "bus2": names[k], "phases": list(ph), "nodes1": n1, "nodes2": n2,
                         "yprim_g": prim.real.tolist(), "yprim_b": prim.imag.tolist(),
                         "length_km": km})
        for i, ni in enumerate(n1 + n2):
            for j, nj in enumerate(n1 + n2):
                rows.append(ni)
                cols.append(nj)
                g.append(float(prim[i, j].real))
                b.append(float(prim[i, j].imag))
    leaves = [k for k in range(1, n) if children[k] == 0]
    loads = [{"name": f"Load.ld{k}", "bus": names[k],
              "nodes": [index[f"{names[k]}.{phases[k][0]}"]],
              "conn": "wye", "kw": 5.0, "kvar": 2.0, "kv": 2.4, "model": 1} for k in leaves]
    buses = []
    for k in range(n):
        bus: dict[str, Any] = {"name": names[k], "phases": list(phases[k]), "base_kv_ll": 4.16}
        if coordinates == "all" or (coordinates == "some" and k % 10):
            bus["x"], bus["y"] = round(xy[k][0], 2), round(xy[k][1], 2)
        buses.append(bus)
    load_buses = {names[k] for k in leaves}
    return {
        "format": FORMAT, "name": "synthetic", "frequency_hz": 60.0, "source_bus": "src",
        "nodes": nodes, "node_base_kv": [2.4] * len(nodes), "buses": buses,
        "ybus": {"shape": [len(nodes), len(nodes)], "row": rows, "col": cols, "g_s": g, "b_s": b},
        "branches": branches, "shunts": [], "loads": loads,
        "zero_injection_buses": [x for x in names[1:] if x not in load_buses],
        "pmus": [{"bus": "src", "branches": ["Line.l1"]}],
    }


def write_synthetic_feeder(folder: Path, **kwargs: Any) -> Path:
    """Write :func:`synthetic_feeder` as ``folder/feeder.json``; returns its path."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "feeder.json"
    path.write_text(json.dumps(synthetic_feeder(**kwargs)))
    return path


def synthetic_estimate(feeder: Any, seed: int = 0) -> Any:
    """An estimate of ``feeder`` whose magnitudes fall with the distance from the source.

    Args:
        feeder: a loaded :class:`grid.feeder.Feeder`.
        seed: random seed of the small spread between nodes.
    """
    from grid.estimate import Estimate

    rng = np.random.default_rng(seed)
    nominal = {"a": 0.0, "b": -120.0, "c": 120.0}
    vm = 1.04 - 0.1 * rng.random(feeder.n_nodes) ** 2
    va = np.array([nominal.get(p, 0.0) for p in feeder.node_phase]) - rng.random(feeder.n_nodes)
    return Estimate(feeder=feeder, v_pu=None, polar=(vm, va), method="wls",  # type: ignore[arg-type]
                    sigma_vm_pu=np.full(feeder.n_nodes, 0.002),
                    sigma_va_deg=np.full(feeder.n_nodes, 0.05), observable=True,
                    reason="synthetic estimate for the page's render time", elapsed_ms=1.0)
