"""The study on any model folder: simulate its year, train, score every method.

:func:`folder_study` runs on a folder that ``dsse import-feeder`` wrote (``feeder.json``,
and ``conditions.json`` if it has one; the laboratory setting where it has none): it
simulates the folder's year under its conditions, trains PAWNN and P2N2 for scenarios 1-3
(the plan of each holds every PMU, the loads, the zero injections and the feeder's
discrete states: taps, controlled capacitors, switches, as network inputs too), and
scores ``mean``, ``ridge``, ``wls``, ``pawnn``, ``p2n2`` and ``auto`` on the same held-out
snapshots of three test sets:

    scenarios      the paper's random 90/10 split
    chronological  train on January-November, test on December (both networks retrained)
    fresh_seed     the same conditions with another seed (loads, source drift, clouds):
                   a year no model saw; the baselines are fitted on the first year

``dsse reproduce --feeder DIR`` writes the result to its own ``--out`` folder
(:func:`reproduce_folder`); ``dsse reproduce`` runs it on the IEEE 123 reference feeder
with its regulators under field conditions as the *field study* beside the lab study.
"""

from __future__ import annotations

import json
import platform
import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from grid.errors import DsseError
from grid.feeder import Feeder
from training.calibrate import calibration_years, year_seeds
from training.conditions import Conditions, load_conditions, save_conditions
from training.dataset import Dataset
from training.simulate import Truth, simulate
from training.train import QUICK, TrainJob, TrainResult, default_config, train_parallel

QUICK_STEPS = 2500
"""Steps of a ``--quick`` year (the first 26 days)."""
FULL_STEPS = 35_040
SCENARIOS = ("1", "2", "3")
SECTIONS = ("scenarios", "chronological", "fresh_seed")
"""The test sets of a study, in the order its report shows them."""


def study_config(arch: str, quick: bool, budget_s: float | None, **over: Any) -> Any:
    """The training configuration of a study's network (``QUICK`` epochs when quick)."""
    cfg = default_config(arch, **over)
    if quick:
        cfg = replace(cfg, **QUICK)
    elif budget_s is not None:
        cfg = replace(cfg, max_seconds=budget_s)
    return cfg


def copy_folder(src: Path, dst: Path) -> Path:
    """``feeder.json`` and ``conditions.json`` of ``src`` in a fresh folder ``dst``."""
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("feeder.json", "conditions.json"):
        if (src / name).is_file():
            shutil.copyfile(src / name, dst / name)
    return dst


def study_truth(folder: Path, steps: int | None, conditions: Conditions,
                progress: bool) -> Truth:
    """The stored truth of ``folder`` when it is this year, else a fresh simulation.

    The stored one is reused only if it was simulated for this feeder, under exactly
    these conditions and for this many steps.
    """
    feeder = Feeder.load(folder)
    want = steps or FULL_STEPS
    try:
        t = Truth.load(folder, mmap=False)
        meta = t.metadata
        if (meta.get("feeder_sha256") == feeder.sha256 and t.steps == want
                and meta.get("conditions") == conditions.to_json()):
            return t
    except DsseError:
        pass
    return simulate(folder, snapshots=steps, conditions=conditions, progress=progress)


def feeder_scenarios(folder: Path) -> tuple[tuple[str, ...], dict[str, str]]:
    """The scenarios whose plan the folder's feeder admits, and why the others do not.

    Scenario 3 removes fourteen named loads of IEEE 123; on another feeder it is skipped.
    """
    from grid.measurements import load_scenario, make_plan

    feeder = Feeder.load(folder)
    ok: list[str] = []
    skipped: dict[str, str] = {}
    for sc in SCENARIOS:
        try:
            make_plan(feeder, load_scenario(sc))
            ok.append(sc)
        except DsseError as exc:
            skipped[sc] = str(exc)
    return tuple(ok), skipped


def folder_study(
    folder: str | Path,
    quick: bool = False,
    seed: int = 0,
    progress: bool = True,
    budget_s: float | None = 400.0,
    workers: int = 2,
    wls_max: int | None = None,
    chronological: tuple[str, ...] | None = None,
) -> tuple[dict[str, Any], dict[str, dict[str, TrainResult]]]:
    """Simulate, train and score on one model folder (see the module docstring).

    Args:
        folder: the model folder (``feeder.json``; ``conditions.json`` if any). A full
            run simulates into ``folder/truth`` (reusing it when it is the same year); a
            quick run works on a copy, leaving the folder as it is.
        quick: :data:`QUICK_STEPS` steps and the ``QUICK`` training settings.
        seed: seed of splits, noise and weights; the fresh year uses the conditions'
            seed + 1.
        progress: progress bars.
        budget_s: training time limit of each network (full runs).
        workers: networks trained at once, each in its own process on one thread.
        wls_max: WLS and ``auto`` on at most this many snapshots of each test set
            (default 200 quick, 500 full: the sparse formulation a feeder with
            regulators needs takes tens of milliseconds a snapshot).
        chronological: scenarios with a chronological split (default: scenario 1 when
            quick, every scenario otherwise).

    Returns:
        The results (``scenarios``, ``chronological``, ``fresh_seed`` with the per-method
        objects of :func:`training.evaluate.evaluate_methods`, ``conditions``, ``steps``,
        ``timings``, ``calibration_years``), the trained random-split networks by
        scenario and arch, and the calibration years their sigmas were fitted on
        (:func:`training.calibrate.calibration_years`: the conditions with seeds + 2,
        + 3 and + 4).

    Raises:
        DsseError: the folder has no feeder, or the feeder cannot be simulated.
    """
    from training.evaluate import evaluate_methods

    t_start = time.perf_counter()
    src = Path(folder)
    if not (src / "feeder.json").is_file():
        raise DsseError(f"{src}: no feeder.json (run dsse import-feeder first)")
    cond = load_conditions(src) or Conditions.lab()
    steps = QUICK_STEPS if quick else None
    wls_n = wls_max if wls_max is not None else (200 if quick else 500)
    scenarios, skipped = feeder_scenarios(src)
    chrono = chronological if chronological is not None else (("1",) if quick else scenarios)
    chrono = tuple(sc for sc in chrono if sc in scenarios)
    tmp = Path(tempfile.mkdtemp(prefix="dsse-study-"))
    try:
        work = copy_folder(src, tmp / "year") if quick else src
        if not (work / "conditions.json").is_file():
            save_conditions(work, cond)
        truth = study_truth(work, steps, cond, progress)
        fresh_cond = replace(cond, seed=cond.seed + 1)
        fresh_dir = copy_folder(work, tmp / "fresh")
        save_conditions(fresh_dir, fresh_cond)
        fresh = simulate(fresh_dir, snapshots=steps, conditions=fresh_cond, progress=progress)
        cal_years = calibration_years(work, steps, progress=progress)
        timings = {"simulate_s": time.perf_counter() - t_start}

        jobs = [TrainJob(str(work), sc, study_config(arch, quick, budget_s, seed=seed),
                         f"random {sc} {arch}") for sc in scenarios for arch in ("pawnn", "p2n2")]
        jobs += [TrainJob(str(work), sc, study_config(arch, quick, budget_s, seed=seed,
                                                      split="chronological"),
                          f"chronological {sc} {arch}")
                 for sc in chrono for arch in ("pawnn", "p2n2")]
        done = dict(zip([j.desc for j in jobs],
                        train_parallel(jobs, workers=workers, progress=progress,
                                       truths={str(work): truth}), strict=True))
        timings["train_s"] = time.perf_counter() - t_start - timings["simulate_s"]

        results: dict[str, Any] = {k: {} for k in SECTIONS}
        trained: dict[str, dict[str, TrainResult]] = {}
        rows_fresh = np.arange(fresh.steps)
        if fresh.steps > 3504:
            rows_fresh = np.sort(np.random.default_rng([seed, 5]).choice(
                fresh.steps, size=3504, replace=False))
        for sc in scenarios:
            nets = {arch: done[f"random {sc} {arch}"] for arch in ("pawnn", "p2n2")}
            trained[sc] = nets
            ds = nets["p2n2"].dataset
            split = ds.split("random", seed)
            results["scenarios"][sc] = evaluate_methods(ds, split, seed, nets, wls_max=wls_n,
                                                        cal_years=cal_years)
            # a year no model saw: every method on its snapshots, the baselines fitted on
            # the first year's training rows (as the networks were)
            ds_f = ds.with_truth(fresh)
            res = evaluate_methods(ds_f, replace(split, test=rows_fresh), seed, nets,
                                   wls_max=wls_n, rows=rows_fresh, cal_years=cal_years)
            res.update(fitted_baselines(ds, split, ds_f, rows_fresh, seed))
            results["fresh_seed"][sc] = res
        for sc in chrono:
            nets = {arch: done[f"chronological {sc} {arch}"] for arch in ("pawnn", "p2n2")}
            r = nets["p2n2"]
            results["chronological"][sc] = evaluate_methods(r.dataset, r.split, seed, nets,
                                                            wls_max=wls_n, cal_years=cal_years)
        timings["evaluate_s"] = (time.perf_counter() - t_start - timings["simulate_s"]
                                 - timings["train_s"])
        feeder = Feeder.load(work)
        results["conditions"] = cond.to_json()
        results["skipped_scenarios"] = skipped
        results["truth"] = truth_summary(truth)
        results["fresh_truth"] = truth_summary(fresh)
        results["calibration_years"] = year_seeds(cal_years)
        results["feeder"] = {"name": feeder.name, "nodes": feeder.n_nodes,
                             "buses": len(feeder.bus_names), "loads": len(feeder.loads),
                             "pmu_buses": [p.bus for p in feeder.pmus],
                             "sha256": feeder.sha256}
        results["steps"] = int(truth.steps)
        results["wls_max"] = wls_n
        results["timings"] = {k: round(v, 1) for k, v in timings.items()}
        results["seconds"] = round(time.perf_counter() - t_start, 1)
        return results, trained, cal_years
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def truth_summary(truth: Truth) -> dict[str, Any]:
    """What moved in a simulated year: the source band, tap and state ranges."""
    out: dict[str, Any] = {"steps": int(truth.steps)}
    v = np.abs(np.asarray(truth.voltages_pu))
    out["vm_pu_range"] = [float(v.min()), float(v.max())]
    if truth.source_pu is not None:
        s = np.asarray(truth.source_pu)
        out["source_pu_range"] = [float(s.min()), float(s.max())]
    meta = truth.metadata
    for key, names in (("taps", "regulators"), ("capacitors", "capacitors"),
                       ("switches", "switches")):
        a = getattr(truth, key)
        if a is None or np.asarray(a).size == 0:
            continue
        a = np.asarray(a).astype(int)
        out[key] = {str(n): [int(a[:, k].min()), int(a[:, k].max())]
                    for k, n in enumerate(meta.get(names, range(a.shape[1])))}
        out[f"{key}_changes"] = int((np.diff(a, axis=0) != 0).sum())
    return out


def fitted_baselines(ds: Dataset, split: Any, test_ds: Dataset, rows: np.ndarray, seed: int,
                     ) -> dict[str, Any]:
    """``mean`` and ``ridge`` fitted on ``ds``'s training rows, scored on ``test_ds``'s rows."""
    from training.baselines import MeanBaseline, RidgeBaseline
    from training.dataset import STREAM_TRAIN
    from training.train import metrics, test_inputs

    x = test_inputs(test_ds, rows, seed)
    vm_t, va_t = test_ds.targets(rows)
    tr_vm, tr_va = ds.targets(split.train)
    vm, va = MeanBaseline.fit(tr_vm, tr_va).predict(x)
    out = {"mean": {**metrics(vm, vm_t, va, va_t), "ms_per_snapshot": 0.0,
                    "params": int(2 * ds.feeder.n_nodes)}}
    xn_tr = ds.inputs(split.train, seed=seed, stream=STREAM_TRAIN, epoch=0, normalized=True)
    ridge = RidgeBaseline.fit(xn_tr, tr_vm, tr_va)
    vm, va = ridge.predict(ds.normalize(x))
    out["ridge"] = {**metrics(vm, vm_t, va, va_t), "params": int(ridge.weight.size)}
    return out


def ship_models(trained: dict[str, dict[str, TrainResult]], model_dir: str | Path,
                seed: int, extra: dict[str, Any] | None = None,
                cal_years: Sequence[Truth] = ()) -> list[Path]:
    """Scenario 1's P2N2 as the folder's default model, scenarios 2 and 3 as plan models.

    Their sigmas are fitted on ``cal_years`` when given (else the validation snapshots).
    """
    from training.export import export

    info = {"reproduce": {"split": "random", "seed": seed}, **(extra or {})}
    out = []
    _, man = export(trained["1"]["p2n2"], model_dir, extra=info, calibration_years=cal_years)
    out.append(man)
    for sc in ("2", "3"):
        if sc not in trained:
            continue
        name = trained[sc]["p2n2"].dataset.plan.scenario.name
        _, man = export(trained[sc]["p2n2"], model_dir, onnx_name=f"p2n2.{name}.onnx",
                        manifest_name=f"manifest.{name}.json", extra=info,
                        calibration_years=cal_years)
        out.append(man)
    return out


def reproduce_folder(folder: str | Path, out_dir: str | Path, quick: bool = False,
                     seed: int = 0, progress: bool = True, budget_s: float | None = 400.0,
                     workers: int = 2, ship: bool = False) -> dict[str, Any]:
    """``dsse reproduce --feeder DIR``: the study on a folder, its report in ``out_dir``.

    Writes ``out_dir/results.json`` and ``out_dir/README.md``; with ``ship`` (full runs
    only) exports the models into the folder as :func:`ship_models` does.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    res, trained, cal_years = folder_study(folder, quick=quick, seed=seed, progress=progress,
                                           budget_s=budget_s, workers=workers)
    if ship and not quick:
        ship_models(trained, folder, seed, cal_years=cal_years)
    res["meta"] = {"quick": quick, "seed": seed, "folder": str(folder),
                   "machine": f"{platform.machine()}, {platform.python_version()}"}
    from training.reproduce import _clean

    (out / "results.json").write_text(json.dumps(_clean(res), indent=1) + "\n")
    (out / "README.md").write_text(render_folder_readme(res))
    return res


def render_folder_readme(res: dict[str, Any]) -> str:
    """The report of one folder's study: every method on every test set."""
    from training.reproduce import _method_table, _trust_lines

    f, meta = res["feeder"], res.get("meta", {})
    lines = [f"# The study on {f['name']}", "",
             f"Generated by `dsse reproduce --feeder {meta.get('folder', '?')}"
             f"{' --quick' if meta.get('quick') else ''}` ({res['steps']} simulated 15-minute "
             f"steps, seed {meta.get('seed', 0)}, {res['seconds']:.0f} s on "
             f"{meta.get('machine', '?')}). {f['nodes']} nodes, {f['buses']} buses, "
             f"{f['loads']} loads, PMUs at {', '.join(f['pmu_buses'])}.", ""]
    lines += condition_lines(res)
    for sc, why in res.get("skipped_scenarios", {}).items():
        lines += ["", f"Scenario {sc} is not run on this feeder: {why}"]
    lines += ["", "## Random 90/10 split", "", *_method_table(res["scenarios"])]
    lines += ["", "### Calibrated sigmas and auto", "", *_trust_lines(res["scenarios"])]
    lines += ["", "## Chronological split (train on January-November, test on December)", ""]
    lines += _method_table(res["chronological"])
    lines += ["", "## A fresh-seed year (no model saw it)", ""]
    lines += _method_table(res["fresh_seed"])
    lines += ["", "### Calibrated sigmas and auto", "", *_trust_lines(res["fresh_seed"])]
    lines += ["", "## Against the goals", "", *goal_lines(res)]
    return "\n".join(lines) + "\n"


def condition_lines(res: dict[str, Any]) -> list[str]:
    """The conditions of the year and what moved in it."""
    c, t = res["conditions"], res["truth"]
    lines = [f"Conditions: loads {c['loads']}, source {c['source']}"
             + (f" {c['source_min_pu']}-{c['source_max_pu']} p.u." if c["source"] == "profile"
                else "")
             + f", controls {c['controls']}, PV {100 * c['pv_share']:.0f} % of peak load, "
             f"seed {c['seed']}; fresh year seed {c['seed'] + 1}."]
    if "source_pu_range" in t:
        lines.append(f"The source moved over {t['source_pu_range'][0]:.4f}-"
                     f"{t['source_pu_range'][1]:.4f} p.u.; node magnitudes "
                     f"{t['vm_pu_range'][0]:.4f}-{t['vm_pu_range'][1]:.4f} p.u.")
    for key, what in (("taps", "tap changes"), ("capacitors", "capacitor switchings"),
                      ("switches", "switch operations")):
        if key in t:
            lines.append(f"{what}: {t[f'{key}_changes']} over the year's steps (ranges "
                         + ", ".join(f"{k} {v[0]}..{v[1]}" for k, v in t[key].items()) + ").")
    return [" ".join(lines)]


def goal_lines(res: dict[str, Any], sections: tuple[str, ...] = SECTIONS) -> list[str]:
    """P2N2 against ridge and WLS, and auto against the better of P2N2 and WLS."""
    out = ["| test set | scenario | P2N2 ν / ridge ν | P2N2 ν / WLS ν | coverage_90 | auto ν / "
           "min(P2N2, WLS) ν |", "|---|---|---|---|---|---|"]
    for key in sections:
        for s, r in sorted(res.get(key, {}).items()):
            p, ridge, w, a = (r.get(m, {}) for m in ("p2n2", "ridge", "wls", "auto"))
            if p.get("nu") is None:
                continue
            vs_ridge = "–" if ridge.get("nu") is None else f"{p['nu'] / ridge['nu']:.3f}"
            vs_wls = "–" if w.get("nu") is None else f"{p['nu'] / w['nu']:.3f}"
            best = [v for v in (a.get("p2n2_nu_same_snapshots"), w.get("nu")) if v is not None]
            vs_auto = "–" if a.get("nu") is None or not best else f"{a['nu'] / min(best):.3f}"
            cov = "–" if p.get("coverage_90") is None else f"{p['coverage_90']:.3f}"
            out.append(f"| {key} | {s} | {vs_ridge} | {vs_wls} | {cov} | {vs_auto} |")
    return out
