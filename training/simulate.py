"""Time-series three-phase power flows: a year of load profiles through OpenDSS.

The year is cut into chunks of steps; each chunk runs in a worker that compiles the
feeder's embedded OpenDSS source once and then, step by step, sets every load, solves
(controls off) and reads the node voltages, the PMU branch currents and the loads'
actual powers. Chunks run in local worker processes or on a Dask cluster.

The truth is written under ``DIR/truth/``::

    voltages.npy       (steps, nodes) complex node voltages, per unit of each node's base
    pmu_currents.npy   (steps, k) complex PMU branch currents in A (see metadata labels)
    load_p_kw.npy      (steps, loads) actual load active power, kW
    load_q_kvar.npy    (steps, loads) actual load reactive power, kvar
    metadata.json      feeder hash, seed, profile description, versions, labels
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from grid.errors import DsseError
from grid.feeder import Feeder
from training.profiles import ProfileConfig, Profiles, make_profiles

TRUTH_DIR = "truth"
TOLERANCE = 1e-10  # OpenDSS convergence tolerance: Y V = I holds to about this
VLOW_PU = 0.50  # OpenDSS's default Vlowpu: below it every load is constant impedance


@dataclass
class Truth:
    """The simulated truth of a feeder (arrays indexed by step)."""

    voltages_pu: np.ndarray
    pmu_currents_a: np.ndarray
    load_p_kw: np.ndarray
    load_q_kvar: np.ndarray
    metadata: dict[str, Any]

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
        return cls(
            voltages_pu=np.load(d / "voltages.npy", mmap_mode=mode),
            pmu_currents_a=np.load(d / "pmu_currents.npy", mmap_mode=mode),
            load_p_kw=np.load(d / "load_p_kw.npy", mmap_mode=mode),
            load_q_kvar=np.load(d / "load_q_kvar.npy", mmap_mode=mode),
            metadata=json.loads(meta.read_text()),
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


def _power_flow(feeder_doc: dict[str, Any]) -> Any:
    from training.opendss import PowerFlow

    feeder = Feeder(feeder_doc)
    key = feeder.sha256
    pf = _WORKER_PF.get(key)
    if pf is None:
        import opendssdirect as dss

        pf = PowerFlow(feeder)
        dss.Text.Command(f"Set Tolerance={TOLERANCE}")
        dss.Text.Command("Set MaxIterations=50")
        _WORKER_PF.clear()
        _WORKER_PF[key] = pf
    return pf


def run_chunk(feeder_doc: dict[str, Any], p_kw: np.ndarray, q_kvar: np.ndarray,
              with_extras: bool = True) -> dict[str, np.ndarray]:
    """Solve a chunk of steps; returns per-step voltages (p.u.), currents and load powers."""
    pf = _power_flow(feeder_doc)
    feeder = pf.feeder
    steps = p_kw.shape[0]
    v = np.empty((steps, feeder.n_nodes), dtype=complex)
    n_i = len(pmu_current_labels(feeder))
    base = feeder.v_base_v
    for k in range(steps):
        pf.set_loads(p_kw[k], q_kvar[k])
        pf.solve()
        v[k] = pf.voltages_v()
    # currents and load powers follow exactly from the voltages (tests check them
    # against OpenDSS's own element readings)
    if with_extras:
        cur = v @ pmu_current_model(feeder).T
        lp, lq = LoadPowerModel(feeder).powers(v, p_kw, q_kvar)
    else:
        cur = np.zeros((steps, n_i), dtype=complex)
        lp = np.zeros_like(p_kw)
        lq = np.zeros_like(q_kvar)
    v /= base
    return {"voltages_pu": v, "pmu_currents_a": cur, "load_p_kw": lp, "load_q_kvar": lq}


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


def simulate(
    model_dir: str | Path,
    snapshots: int | None = None,
    config: ProfileConfig | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    chunk_size: int = 1000,
    progress: bool = True,
    write: bool = True,
) -> Truth:
    """Simulate the year (or its first ``snapshots`` steps) and write the truth.

    Args:
        model_dir: folder holding ``feeder.json``; the truth goes to ``model_dir/truth``.
        snapshots: number of steps from the start of the year; all 35,040 when None.
        config: profile settings (seed, variability).
        workers: local worker processes; the core count when None.
        scheduler: address of a Dask scheduler; chunks are sent there instead.
        chunk_size: steps per chunk.
        progress: show a progress bar.
        write: write the arrays under ``model_dir/truth``.

    Raises:
        FeederError: the feeder is unusable.
        FeederCompileError: a power flow does not converge.
    """
    from tqdm import tqdm

    model_dir = Path(model_dir)
    feeder = Feeder.load(model_dir)
    profiles = make_profiles(feeder, config)
    n = profiles.p_kw.shape[0] if snapshots is None else min(int(snapshots), profiles.p_kw.shape[0])
    if n <= 0:
        raise DsseError("--snapshots must be at least 1")
    parts = _chunks(n, chunk_size)
    results: list[dict[str, np.ndarray] | None] = [None] * len(parts)
    bar = tqdm(total=n, unit="step", desc=f"simulate {feeder.name}", disable=not progress)
    t0 = time.perf_counter()
    doc = feeder.data
    if scheduler:
        from distributed import Client, as_completed

        with Client(scheduler) as client:
            doc_f = client.scatter(doc, broadcast=True)
            futs = {
                client.submit(run_chunk, doc_f, profiles.p_kw[s], profiles.q_kvar[s], pure=False): i
                for i, s in enumerate(parts)
            }
            for fut in as_completed(futs):
                i = futs[fut]
                results[i] = fut.result()
                bar.update(parts[i].stop - parts[i].start)
    else:
        nw = workers or os.cpu_count() or 1
        if nw <= 1 or len(parts) == 1:
            for i, s in enumerate(parts):
                results[i] = run_chunk(doc, profiles.p_kw[s], profiles.q_kvar[s])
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
                futs2 = {pool.submit(run_chunk, doc, profiles.p_kw[s], profiles.q_kvar[s]): i
                         for i, s in enumerate(parts)}
                for fut in done(futs2):
                    i = futs2[fut]
                    results[i] = fut.result()
                    bar.update(parts[i].stop - parts[i].start)
    bar.close()
    elapsed = time.perf_counter() - t0
    merged = {k: np.concatenate([r[k] for r in results if r is not None]) for k in results[0]}  # type: ignore[index]
    truth = Truth(metadata=_metadata(feeder, profiles, n, elapsed, scheduler), **merged)
    if write:
        write_truth(model_dir, truth)
    return truth


def _metadata(feeder: Feeder, profiles: Profiles, n: int, elapsed: float,
              scheduler: str | None) -> dict[str, Any]:
    from importlib.metadata import version

    import opendssdirect as dss

    return {
        "feeder": feeder.name,
        "feeder_sha256": feeder.sha256,
        "seed": profiles.config.seed,
        "sigma": profiles.config.sigma,
        "steps": n,
        "profiles": profiles.metadata(),
        "nodes": feeder.nodes,
        "loads": [ld.name for ld in feeder.loads],
        "pmu_currents": pmu_current_labels(feeder),
        "opendss_tolerance": TOLERANCE,
        "opendss": dss.Basic.Version().splitlines()[0],
        "dsse_version": version("dsse"),
        "elapsed_s": round(elapsed, 3),
        "executor": "dask" if scheduler else "local",
    }


def write_truth(model_dir: str | Path, truth: Truth) -> Path:
    """Write a :class:`Truth` under ``model_dir/truth``."""
    d = Path(model_dir) / TRUTH_DIR
    d.mkdir(parents=True, exist_ok=True)
    np.save(d / "voltages.npy", truth.voltages_pu)
    np.save(d / "pmu_currents.npy", truth.pmu_currents_a)
    np.save(d / "load_p_kw.npy", truth.load_p_kw)
    np.save(d / "load_q_kvar.npy", truth.load_q_kvar)
    (d / "metadata.json").write_text(json.dumps(truth.metadata, indent=1))
    return d


def solve_steps(feeder: Feeder, steps: Sequence[int], config: ProfileConfig | None = None,
                ) -> Truth:
    """Solve selected steps of the year on demand (one power flow each), in this process."""
    profiles = make_profiles(feeder, config)
    idx = np.asarray(steps, dtype=int)
    if (idx < 0).any() or (idx >= profiles.p_kw.shape[0]).any():
        raise DsseError(f"step index out of range 0..{profiles.p_kw.shape[0] - 1}")
    out = run_chunk(feeder.data, profiles.p_kw[idx], profiles.q_kvar[idx])
    meta = _metadata(feeder, profiles, len(idx), 0.0, None)
    meta["steps_index"] = idx.tolist()
    return Truth(metadata=meta, **out)


ProgressFn = Callable[[int], None]
