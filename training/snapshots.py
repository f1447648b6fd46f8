"""Snapshots: one simulated step turned into measurements by a scenario.

The truth of a step comes from ``DIR/truth`` when ``dsse simulate`` has written it with
the same feeder, seed and conditions, and is otherwise computed on demand under the
folder's conditions (``DIR/conditions.json``: its source voltage, PV and controls; the
laboratory setting without one), so that ``dsse snapshot`` works on a fresh clone.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from grid.errors import DsseError
from grid.feeder import Feeder
from grid.measurements import MeasurementPlan, load_scenario, make_plan, truth_json
from training.conditions import load_conditions
from training.profiles import STEPS_PER_YEAR, ProfileConfig
from training.simulate import Truth, solve_steps

STATE_ARRAYS = ("taps", "capacitors", "switches")


def truth_states(truth: Truth, rows: slice) -> dict[str, np.ndarray]:
    """The discrete states a truth holds for some rows (those it has)."""
    out: dict[str, np.ndarray] = {}
    for key in STATE_ARRAYS:
        arr = getattr(truth, key, None)
        if arr is not None:
            out[key] = np.asarray(arr[rows])
    return out


def noise_rng(seed: int, index: int) -> np.random.Generator:
    """The noise generator of snapshot ``index`` under noise seed ``seed``."""
    return np.random.default_rng([int(seed), int(index)])


def step_truth(model_dir: str | Path, index: int, profile_seed: int = 0,
               sigma: float = 0.25) -> tuple[Feeder, Truth]:
    """The truth of one step: from the stored simulation if it matches, else solved now.

    Both under the folder's conditions (see the module docstring).
    """
    feeder = Feeder.load(model_dir)
    if not 0 <= index < STEPS_PER_YEAR:
        raise DsseError(f"--index must be in 0..{STEPS_PER_YEAR - 1}, got {index}")
    cond = load_conditions(model_dir)
    try:
        truth = Truth.load(model_dir)
        meta = truth.metadata
        same_conditions = cond is None or meta.get("conditions") in (None, cond.to_json())
        if (meta.get("feeder_sha256") == feeder.sha256 and meta.get("seed") == profile_seed
                and abs(meta.get("sigma", -1) - sigma) < 1e-12 and index < truth.steps
                and same_conditions):
            sl = slice(index, index + 1)
            one = Truth(
                voltages_pu=np.asarray(truth.voltages_pu[sl]),
                pmu_currents_a=np.asarray(truth.pmu_currents_a[sl]),
                load_p_kw=np.asarray(truth.load_p_kw[sl]),
                load_q_kvar=np.asarray(truth.load_q_kvar[sl]),
                metadata=meta,
            )
            for key in STATE_ARRAYS:  # the step's taps, capacitors and switches
                arr = getattr(truth, key, None)
                if arr is not None:
                    setattr(one, key, np.asarray(arr[sl]))
            return feeder, one
    except DsseError:
        pass
    return feeder, solve_steps(feeder, [index], ProfileConfig(seed=profile_seed, sigma=sigma),
                               conditions=cond)


def make_snapshot(
    model_dir: str | Path,
    scenario: str,
    index: int,
    seed: int = 0,
    noiseless: bool = False,
    with_truth: bool = False,
    profile_seed: int = 0,
) -> dict[str, Any]:
    """One snapshot as the JSON body the service accepts.

    Args:
        model_dir: folder with ``feeder.json`` (and perhaps ``truth/``).
        scenario: scenario number, name or YAML path.
        index: 15-minute step of the year.
        seed: noise seed.
        noiseless: draw no noise (the sigmas are still given).
        with_truth: add every node's true voltage.
        profile_seed: seed of the load profiles.
    """
    feeder, truth = step_truth(model_dir, index, profile_seed)
    plan = make_plan(feeder, load_scenario(scenario))
    return snapshot_from_truth(plan, truth, 0, index, seed, noiseless, with_truth)


def snapshot_from_truth(plan: MeasurementPlan, truth: Truth, row: int, index: int, seed: int,
                        noiseless: bool, with_truth: bool) -> dict[str, Any]:
    """Snapshot JSON of row ``row`` of a truth (step ``index`` of the year)."""
    rng = None if noiseless else noise_rng(seed, index)
    sl = slice(row, row + 1)
    vals, sig = plan.sample(truth.voltages_pu[sl], truth.pmu_currents_a[sl], truth.load_p_kw[sl],
                            truth.load_q_kvar[sl], rng, states=truth_states(truth, sl))
    body: dict[str, Any] = {
        "feeder": plan.feeder.name,
        "scenario": plan.scenario.name,
        "index": int(index),
        "measurements": plan.snapshot_json(vals[0], sig[0]),
    }
    if with_truth:
        body["truth"] = truth_json(plan.feeder, truth.voltages_pu[row])
        states = truth_states(truth, sl)
        f = plan.feeder
        if states:
            body["truth"]["states"] = {
                **{r.name: int(states["taps"][0, k]) for k, r in enumerate(f.regulators)
                   if "taps" in states},
                **{c.name: int(states["capacitors"][0, k]) for k, c in enumerate(f.capacitors)
                   if "capacitors" in states},
                **{s.name: bool(states["switches"][0, k]) for k, s in enumerate(f.switches)
                   if "switches" in states}}
    return body
