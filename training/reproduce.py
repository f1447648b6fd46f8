"""``dsse reproduce``: the paper's study end to end, and the figures to beat it.

On ``feeders/ieee123``: import the feeder, simulate the year, train PAWNN and P2N2 for
scenarios 1-3, and score WLS, PAWNN, P2N2 and the ``mean`` and ``ridge`` baselines on
the same held-out snapshots. Beside the paper's random 90/10 split the run reports a
chronological split (first eleven months / last month), operating points simulated with
a profile seed no model saw, a second load-variability level (50 %), and the error
against the number of missing meters. Writes ``results.json``, ``README.md`` (the
paper's Tables I and II beside ours) and the figures; ships scenario 1's P2N2 to
``models/ieee123`` unless told not to.

Beside it (``field``, on by default) the *field study* (:mod:`training.study`): the IEEE
123 reference feeder with its regulators and switches (``feeders/ieee123-reference``,
PMUs at 149 and 60) under :meth:`Conditions.field` (source over 0.95-1.05 p.u., controls
acting, PV at 30 %), scenarios 1-3 with the tap, capacitor and switch states in the plan
and as network inputs, every method on the random split (``field``), the chronological
split (``field_chronological``) and a fresh-seed field year (``field_fresh_seed``);
``field_meta`` holds its conditions, what moved in the year and its timings. Its models
ship to ``models/ieee123-field`` (scenario 1 default, 2 and 3 as plan models) with the
folder's ``conditions.json``.
"""

from __future__ import annotations

import json
import platform
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from grid.feeder import Feeder
from training.calibrate import calibration_years, year_seeds
from training.conditions import Conditions
from training.dataset import Dataset
from training.evaluate import (
    evaluate_methods,
    node_errors,
    plot_error_distribution,
    plot_profile,
    profile_along_feeder,
)
from training.profiles import ProfileConfig
from training.simulate import Truth, simulate
from training.study import fitted_baselines, ship_models, study_config
from training.train import (
    TrainJob,
    TrainResult,
    error_vs_missing,
    train_parallel,
)

PAPER_NU = {"1": {"wls": 0.0019, "pawnn": 0.0345, "p2n2": 0.0346},
            "2": {"wls": 0.1188, "pawnn": 0.0344, "p2n2": 0.0346},
            "3": {"wls": None, "pawnn": 0.0342, "p2n2": 0.0347}}
PAPER_S = {"1": {"wls": 2.7299, "pawnn": 0.0198, "p2n2": 0.0173},
           "2": {"wls": 2.8212, "pawnn": 0.0189, "p2n2": 0.0171},
           "3": {"wls": None, "pawnn": 0.0172, "p2n2": 0.0156}}
METHODS = ("mean", "ridge", "wls", "pawnn", "p2n2", "auto")
QUICK_STEPS = 2500


def _truth_for(folder: Path, steps: int | None, config: ProfileConfig, progress: bool) -> Truth:
    """The stored truth of ``folder`` if it matches, else a fresh simulation."""
    feeder = Feeder.load(folder)
    try:
        t = Truth.load(folder, mmap=False)
        meta = t.metadata
        want = steps or 35_040
        if (meta.get("feeder_sha256") == feeder.sha256 and meta.get("seed") == config.seed
                and abs(meta.get("sigma", -1) - config.sigma) < 1e-12 and t.steps == want):
            return t
    except Exception:
        pass
    return simulate(folder, snapshots=steps, config=config, progress=progress,
                    conditions=Conditions.lab())


FIELD_DSS = "feeders/ieee123-reference/IEEE123Master.dss"
FIELD_PMUS = ("149", "60")
FIELD_NAME = "ieee123-field"
FIELD_SECTIONS = {"field": "scenarios", "field_chronological": "chronological",
                  "field_fresh_seed": "fresh_seed"}
"""The field study's sections of ``results.json`` and the study's test set each holds."""


def reproduce(
    out_dir: str | Path = "reports",
    feeder_dss: str | Path = "feeders/ieee123/master.dss",
    model_dir: str | Path = "models/ieee123",
    quick: bool = False,
    seed: int = 0,
    ship: bool = True,
    progress: bool = True,
    budget_s: float | None = 400.0,
    workers: int = 2,
    field: bool = True,
    field_dss: str | Path = FIELD_DSS,
    field_model_dir: str | Path = f"models/{FIELD_NAME}",
    field_budget_s: float | None = 240.0,
) -> dict[str, Any]:
    """Run the whole study; returns the results document (also written to ``out_dir``).

    Args:
        out_dir: where ``results.json``, ``README.md`` and the figures go.
        feeder_dss: the OpenDSS feeder.
        model_dir: the model folder (``feeder.json``; the truth is simulated under it).
        quick: a short year and few epochs (a few minutes), in a temporary folder.
        seed: seed of splits, noise and weights.
        ship: export scenario 1's P2N2 to ``model_dir`` (full runs only).
        progress: progress bars.
        budget_s: training time limit of each network (full runs).
        workers: networks trained at once, each in its own process on one thread.
        field: run the field study too (module docstring).
        field_dss: the field feeder's OpenDSS entry file.
        field_model_dir: the field models' folder (``feeder.json``, ``conditions.json``).
        field_budget_s: training time limit of each field network (full runs).
    """
    from training.opendss import import_feeder, write_feeder

    t_start = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="dsse-reproduce-"))
    steps = QUICK_STEPS if quick else None
    doc = import_feeder(feeder_dss, ["149", "60"], name="ieee123")
    work = Path(model_dir)
    if quick or not (work / "feeder.json").is_file() or \
            not Feeder.load(work).same_network(Feeder(doc)):
        work = tmp / "ieee123"
        write_feeder(doc, work)
    truth = _truth_for(work, steps, ProfileConfig(seed=0), progress)
    timings: dict[str, float] = {"simulate_s": truth.metadata.get("elapsed_s", 0.0)}

    results: dict[str, Any] = {"scenarios": {}, "chronological": {}, "unseen_profile_seed": {},
                               "variability_50": {}, "missing_meters": {}}
    # the other truths first: every network then trains at once, two at a time
    other = tmp / "seed1"
    write_feeder(doc if work != Path(model_dir) else Feeder.load(work).data, other)
    t1 = simulate(other, snapshots=steps, config=ProfileConfig(seed=1), progress=progress,
                  conditions=Conditions.lab())
    var = tmp / "var50"
    write_feeder(Feeder.load(work).data, var)
    t50 = simulate(var, snapshots=steps, config=ProfileConfig(seed=0, sigma=0.5),
                   conditions=Conditions.lab(),
                   progress=progress)
    cal_years = calibration_years(work, steps, progress=progress)
    timings["simulate_others_s"] = time.perf_counter() - t_start
    chrono = ("1",) if quick else ("1", "2", "3")
    jobs = [TrainJob(str(work), sc, study_config(arch, quick, budget_s, seed=seed),
                     f"scenario {sc} {arch}") for sc in ("1", "2", "3")
            for arch in ("pawnn", "p2n2")]
    jobs += [TrainJob(str(work), sc, study_config("p2n2", quick, budget_s, seed=seed,
                                             split="chronological"), f"chronological {sc} p2n2")
             for sc in chrono]
    jobs.append(TrainJob(str(var), "1", study_config("p2n2", quick, budget_s, seed=seed),
                         "variability 50% p2n2"))
    done = dict(zip([j.desc for j in jobs],
                    train_parallel(jobs, workers=workers, progress=progress,
                                   truths={str(work): truth, str(var): t50}), strict=True))
    timings["train_s"] = time.perf_counter() - t_start - timings["simulate_others_s"]

    trained: dict[str, dict[str, TrainResult]] = {}
    datasets: dict[str, Dataset] = {}
    profiles: dict[str, Any] = {}
    wls_max = 200 if quick else 1500
    for sc in ("1", "2", "3"):
        nets = {arch: done[f"scenario {sc} {arch}"] for arch in ("pawnn", "p2n2")}
        ds = nets["p2n2"].dataset
        split = ds.split("random", seed)
        results["scenarios"][sc] = evaluate_methods(ds, split, seed, nets, wls_max=wls_max,
                                                    cal_years=cal_years)
        trained[sc], datasets[sc] = nets, ds
        # the snapshot with the lowest voltage of the test rows shows the most
        vm_t, _ = ds.targets(split.test)
        row = int(split.test[int(np.argmin(vm_t.min(axis=1)))])
        profiles[sc] = profile_along_feeder(ds, row, seed, nets)

    # chronological split: train on the first eleven months, test on the last
    for sc in chrono:
        res = done[f"chronological {sc} p2n2"]
        ds = res.dataset
        results["chronological"][sc] = evaluate_methods(ds, res.split, seed, {"p2n2": res},
                                                        wls_max=200 if quick else 1000,
                                                        cal_years=cal_years)

    # operating points of a profile seed no model saw
    rows1 = np.random.default_rng([seed, 5]).choice(t1.steps, size=min(3504, t1.steps),
                                                    replace=False)
    for sc in ("1", "2", "3"):
        ds = datasets[sc]
        split = ds.split("random", seed)
        ds1 = ds.with_truth(t1)
        res = evaluate_methods(ds1, replace(split, test=np.sort(rows1)), seed, trained[sc],
                               wls=False, rows=np.sort(rows1), cal_years=cal_years)
        # the baselines are fitted on the original year's training rows
        base = fitted_baselines(ds, split, ds1, np.sort(rows1), seed)
        res.update(base)
        results["unseen_profile_seed"][sc] = res

    # a second load-variability level
    r50 = done["variability 50% p2n2"]
    results["variability_50"]["1"] = evaluate_methods(r50.dataset, r50.split, seed,
                                                      {"p2n2": r50},
                                                      wls_max=200 if quick else 1000)
    timings["evaluate_s"] = (time.perf_counter() - t_start - timings["train_s"]
                             - timings["simulate_others_s"])

    # error against the number of missing meters (scenario 1's P2N2)
    s1 = trained["1"]["p2n2"]
    results["missing_meters"]["1"] = error_vs_missing(s1, datasets["1"].split("random",
                                                                              seed).test)

    # figures
    figures = []
    for sc, prof in profiles.items():
        p = plot_profile(prof, f"Scenario {sc}: phase A voltage magnitude, test snapshot "
                         f"{prof['row']}", out / f"fig_profile_scenario{sc}.png")
        figures.append(p.name)
        results["scenarios"][sc]["_profile_row"] = prof["row"]
    ds1s = datasets["1"]
    split1 = ds1s.split("random", seed)
    errs = node_errors(ds1s, split1.test, seed, trained["1"], split1)
    figures.append(plot_error_distribution(
        errs, "Scenario 1: per-node magnitude errors on the test snapshots",
        out / "fig_error_distribution.png").name)
    figures.append(_plot_missing(results["missing_meters"]["1"], out / "fig_missing_meters.png"))

    if ship and not quick:
        # scenario 1 the default, the other plans' models beside it
        ship_models(trained, model_dir, seed, cal_years=cal_years)

    if field:
        # the lab's figures first, so that a field study that fails leaves them on disk
        (out / "results.json").write_text(json.dumps(_clean(results), indent=1) + "\n")
        results.update(field_study(field_dss, field_model_dir, tmp, quick=quick, seed=seed,
                                   ship=ship, progress=progress, budget_s=field_budget_s,
                                   workers=workers))

    from grid.topology import Topology

    topo = Topology.from_feeder(Feeder.load(work))
    results["topology"] = topo.describe()
    results["meta"] = {
        "quick": quick, "seed": seed, "steps": int(truth.steps),
        "feeder_sha256": Feeder.load(work).sha256, "figures": figures,
        "seconds": round(time.perf_counter() - t_start, 1),
        "machine": f"{platform.machine()}, {platform.python_version()}",
        "paper": {"nu": PAPER_NU, "seconds_per_snapshot": PAPER_S},
        "timings": {k: round(v, 1) for k, v in timings.items()},
        "calibration_years": year_seeds(cal_years),
    }
    (out / "results.json").write_text(json.dumps(_clean(results), indent=1) + "\n")
    (out / "README.md").write_text(render_readme(results))
    shutil.rmtree(tmp, ignore_errors=True)
    return results


def field_study(field_dss: str | Path, model_dir: str | Path, tmp: Path, quick: bool, seed: int,
                ship: bool, progress: bool, budget_s: float | None, workers: int,
                ) -> dict[str, Any]:
    """The field study's sections of ``results.json`` (module docstring).

    The study runs in ``model_dir`` where its ``feeder.json`` is this feeder's (its truth
    is then cached there) or where the models are to be shipped; else in ``tmp``.
    """
    from training.conditions import load_conditions, save_conditions
    from training.opendss import import_feeder, write_feeder
    from training.study import folder_study

    doc = import_feeder(field_dss, list(FIELD_PMUS), name=FIELD_NAME)
    cond = Conditions.field()
    work = Path(model_dir)
    same = ((work / "feeder.json").is_file() and Feeder.load(work).same_network(Feeder(doc))
            and load_conditions(work) in (None, cond))
    if not same and not (ship and not quick):
        work = tmp / FIELD_NAME
    if not same:
        write_feeder(doc, work)
    save_conditions(work, cond)
    res, trained, cal_years = folder_study(work, quick=quick, seed=seed, progress=progress,
                                           budget_s=budget_s, workers=workers)
    if ship and not quick:
        ship_models(trained, work, seed, cal_years=cal_years)
    out: dict[str, Any] = {key: res[sec] for key, sec in FIELD_SECTIONS.items()}
    out["field_meta"] = {k: res[k] for k in ("conditions", "truth", "fresh_truth", "feeder",
                                             "steps", "wls_max", "timings", "seconds",
                                             "calibration_years")}
    return out


def _plot_missing(rows: list[dict[str, Any]], path: Path) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5))
    key = "missing" if rows and "missing" in rows[0] else next(iter(rows[0]))
    ax.plot([r[key] for r in rows], [r["nu"] for r in rows], marker="o", color="tab:red",
            label="P2N2")
    ax.axhline(3.46e-4, color="gray", linestyle="--", linewidth=1, label="goal (paper / 100)")
    ax.set_xlabel("load meters missing from each snapshot")
    ax.set_ylabel("ν (p.u.²)")
    ax.set_yscale("log")
    ax.set_title("Scenario 1: P2N2 error against missing meters")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name


def _clean(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def _fmt(x: Any, spec: str = ".3g") -> str:
    if x is None:
        return "–"
    return format(x, spec)


def render_readme(results: dict[str, Any]) -> str:
    """The report: the paper's tables with ours beside them, and what differs and why."""
    meta = results["meta"]
    sc = results["scenarios"]
    lines = [
        "# Reproducing and beating P2N2 on the IEEE 123-node feeder",
        "",
        f"Generated by `dsse reproduce{' --quick' if meta['quick'] else ''}` "
        f"({meta['steps']} simulated 15-minute steps, seed {meta['seed']}, "
        f"{meta['seconds']:.0f} s on {meta['machine']}). Every figure below comes from "
        "`results.json` beside this file; every method is scored on the same held-out "
        "snapshots (random 90/10 split, as the paper).",
        "",
        "## Table I: average estimation accuracy ν (p.u.²)",
        "",
        "ν is the paper's figure: the mean over test snapshots of the sum over all 247 "
        "bus-phase nodes of the squared voltage-magnitude error.",
        "",
        "| scenario | WLS (paper) | WLS (ours) | PAWNN (paper) | PAWNN (ours) | P2N2 (paper) "
        "| P2N2 (ours) | mean baseline | ridge baseline |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in ("1", "2", "3"):
        r = sc[s]
        wls = r.get("wls", {})
        wls_txt = _fmt(wls.get("nu")) if wls.get("nu") is not None else \
            f"unobservable ({wls.get('unobservable', 0)}/{wls.get('snapshots', 0)})"
        lines.append(
            f"| {s} | {_fmt(PAPER_NU[s]['wls'])} | {wls_txt} | {PAPER_NU[s]['pawnn']} | "
            f"{_fmt(r['pawnn']['nu'])} | {PAPER_NU[s]['p2n2']} | **{_fmt(r['p2n2']['nu'])}** | "
            f"{_fmt(r['mean']['nu'])} | {_fmt(r['ridge']['nu'])} |")
    lines += [
        "",
        "## Table II: estimation time per snapshot",
        "",
        "Ours: median of single snapshots on one CPU thread (onnxruntime for the networks, "
        "our sparse Gauss-Newton for WLS); the paper's MATLAB/TensorFlow figures beside them.",
        "",
        "| scenario | WLS (paper) | WLS (ours) | PAWNN (paper) | PAWNN (ours) | P2N2 (paper) "
        "| P2N2 (ours) |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in ("1", "2", "3"):
        r = sc[s]
        wms = r.get("wls", {}).get("ms_per_snapshot")
        lines.append(
            f"| {s} | {_fmt(PAPER_S[s]['wls'])} s | "
            f"{'–' if wms is None else f'{wms:.2f} ms'} | {PAPER_S[s]['pawnn']} s | "
            f"{r['pawnn']['ms_per_snapshot']:.3f} ms | {PAPER_S[s]['p2n2']} s | "
            f"{r['p2n2']['ms_per_snapshot']:.3f} ms |")
    lines += ["", "## Every method, every figure", ""]
    lines += _method_table(sc)
    lines += ["", "## Calibrated sigmas and the service's answer (auto)", ""]
    lines += _trust_lines(sc)
    lines += ["", "## Chronological split (train on January-November, test on December)", ""]
    lines += _method_table(results["chronological"])
    lines += ["", "## Operating points from a profile seed no model saw (seed 1)", ""]
    lines += _method_table(results["unseen_profile_seed"])
    lines += ["", "## Load variability 50 % (scenario 1)", ""]
    lines += _method_table(results["variability_50"])
    lines += ["", "## Missing meters (scenario 1, P2N2)", "",
              "| meters missing | ν | MAE (p.u.) |", "|---|---|---|"]
    for r in results["missing_meters"].get("1", []):
        k = r.get("missing", r.get("count"))
        lines.append(f"| {k} | {_fmt(r['nu'])} | {_fmt(r.get('mae_pu'))} |")
    topo = results.get("topology", {})
    lines += ["", "## Topology", ""]
    for k, p in enumerate(topo.get("partitions", []), start=1):
        lines.append(f"- partition {k}: {len(p['buses'])} buses, diameter "
                     f"{p['diameter_hops']} hops, PMUs {', '.join(p['pmu_buses'])}")
    lines.append(f"- layers: {topo.get('layers')}")
    lines += ["", "## Against the goals", ""]
    lines += _goal_lines(results)
    if "field" in results:
        lines += ["", *field_readme(results)]
    lines += ["", "## Figures", ""]
    for f in meta["figures"]:
        lines.append(f"![{f}]({f})")
    lines += ["", "## What differs from the paper, and why", "", DIFFERENCES, ""]
    return "\n".join(lines)


def field_readme(results: dict[str, Any]) -> list[str]:
    """The field study's part of the report: its table beside the lab's, every figure."""
    from training.study import condition_lines, goal_lines

    fm, lab, fld = results["field_meta"], results["scenarios"], results["field"]
    feeder = fm["feeder"]
    lines = ["## The field study: IEEE 123 with its regulators, under field conditions", "",
             f"`{feeder['name']}`: the IEEE 123 reference feeder with its seven regulators, "
             f"four capacitors and eight switches ({feeder['nodes']} nodes, "
             f"{feeder['buses']} buses), PMUs at {', '.join(feeder['pmu_buses'])}; "
             f"{fm['steps']} simulated 15-minute steps, {fm['seconds']:.0f} s. Every plan "
             "holds the tap, capacitor and switch states as SCADA reports them, and the "
             "networks take them as inputs beside the PMUs (bus 149's is the substation's). "
             "WLS and auto are scored on the first "
             f"{fm['wls_max']} snapshots of each test set.", ""]
    lines += condition_lines(fm)
    lines += ["", "### ν (p.u.²), lab beside field (random 90/10 split)", "",
              "| scenario | WLS lab | P2N2 lab | auto lab | WLS field | ridge field | "
              "P2N2 field | auto field | P2N2 coverage_90 field |",
              "|---|---|---|---|---|---|---|---|---|"]
    for s in ("1", "2", "3"):
        a, b = lab.get(s, {}), fld.get(s, {})
        lines.append(
            f"| {s} | {_fmt(a.get('wls', {}).get('nu'))} | {_fmt(a.get('p2n2', {}).get('nu'))} "
            f"| {_fmt(a.get('auto', {}).get('nu'))} | {_fmt(b.get('wls', {}).get('nu'))} | "
            f"{_fmt(b.get('ridge', {}).get('nu'))} | **{_fmt(b.get('p2n2', {}).get('nu'))}** | "
            f"{_fmt(b.get('auto', {}).get('nu'))} | "
            f"{_fmt(b.get('p2n2', {}).get('coverage_90'), '.3f')} |")
    for key, title in (("field", "Random 90/10 split"),
                       ("field_chronological", "Chronological split (January-November / "
                        "December)"),
                       ("field_fresh_seed", "A fresh-seed field year (no model saw it)")):
        lines += ["", f"### Field: {title}", "", *_method_table(results[key])]
        lines += ["", *_trust_lines(results[key])]
    lines += ["", "### Field: against the goals", ""]
    lines += goal_lines({"scenarios": results["field"],
                         "chronological": results["field_chronological"],
                         "fresh_seed": results["field_fresh_seed"]})
    return lines


def _trust_lines(block: dict[str, Any]) -> list[str]:
    """P2N2's coverage and auto against the better of P2N2 and WLS, per scenario."""
    out = ["`coverage_90`: the share of node-phases whose true magnitude lies within ±1.645 "
           "of P2N2's calibrated sigmas (split conformal on three calibration years, "
           "profile seeds 2-4, that no network trained on: sigmas for a year not yet seen). "
           "`auto` is the service's answer on the snapshots WLS is scored on, beside P2N2 "
           "on the same snapshots.", "",
           "| scenario | coverage_90 | per node (min–max) | auto ν | P2N2 ν (same) | WLS ν "
           "| auto / min | auto answered with |", "|---|---|---|---|---|---|---|---|"]
    for s, r in block.items():
        p, a, w = r.get("p2n2", {}), r.get("auto", {}), r.get("wls", {})
        if p.get("coverage_90") is None:
            continue
        best = [v for v in (a.get("p2n2_nu_same_snapshots"), w.get("nu")) if v is not None]
        ratio = "–" if a.get("nu") is None or not best else f"{a['nu'] / min(best):.3f}"
        used = ", ".join(f"{k} {v}" for k, v in sorted(a.get("methods", {}).items()))
        out.append(f"| {s} | {p['coverage_90']:.3f} | {_fmt(p.get('coverage_90_node_min'))}–"
                   f"{_fmt(p.get('coverage_90_node_max'))} | {_fmt(a.get('nu'))} | "
                   f"{_fmt(a.get('p2n2_nu_same_snapshots'))} | {_fmt(w.get('nu'))} | {ratio} | "
                   f"{used} |")
    return out


def _goal_lines(results: dict[str, Any]) -> list[str]:
    """P2N2 against ridge and PAWNN on every split, from the results."""
    out = ["| split | scenario | P2N2 ν / ridge ν | P2N2 ν / PAWNN ν | P2N2 params / PAWNN "
           "params |", "|---|---|---|---|---|"]
    for key, label in (("scenarios", "random 90/10"), ("chronological", "chronological"),
                       ("unseen_profile_seed", "unseen profile seed"),
                       ("variability_50", "variability 50 %")):
        for s, r in sorted(results.get(key, {}).items()):
            p2n2, ridge, pawnn = r.get("p2n2", {}), r.get("ridge", {}), r.get("pawnn", {})
            if p2n2.get("nu") is None or ridge.get("nu") is None:
                continue
            vs_pawnn = "–" if pawnn.get("nu") is None else f"{p2n2['nu'] / pawnn['nu']:.4f}"
            params = "–" if not pawnn.get("params") else \
                f"{p2n2['params'] / pawnn['params']:.3f}"
            out.append(f"| {label} | {s} | {p2n2['nu'] / ridge['nu']:.4f} | {vs_pawnn} | "
                       f"{params} |")
    return out


def _method_table(block: dict[str, Any]) -> list[str]:
    out = ["| scenario | method | ν | MAE (p.u.) | RMSE (p.u.) | max (p.u.) | angle MAE (°) "
           "| ms/snapshot | params |", "|---|---|---|---|---|---|---|---|---|"]
    for s, by in block.items():
        for m in METHODS:
            r = by.get(m)
            if not r:
                continue
            if r.get("nu") is None:
                out.append(f"| {s} | {m} | unobservable in {r.get('unobservable')} of "
                           f"{r.get('snapshots')} | | | | | | |")
                continue
            out.append(
                f"| {s} | {m} | {_fmt(r['nu'])} | {_fmt(r.get('mae_pu'))} | "
                f"{_fmt(r.get('rmse_pu'))} | {_fmt(r.get('max_pu'))} | "
                f"{_fmt(r.get('va_mae_deg'))} | {_fmt(r.get('ms_per_snapshot'))} | "
                f"{r.get('params', '–')} |")
    return out


DIFFERENCES = """\
- **Our own year.** The paper's smart-meter year is not public. Ours is demandlib's BDEW
  standard load profiles (H0 and G0-G6) with an autocorrelated per-load variation of 25 %
  and a drifting power factor, through OpenDSS with regulator controls off.
- **Measurements.** As the paper: PMU voltage and branch-current phasors at buses 149 and
  60 (1 % / 0.01 rad maximum error), pseudo loads (30 % / 50 %), zero injections
  (0.001 %); maximum error = 3σ. We keep one power measurement per load (91), where the
  paper counts load buses (85); we find 34 zero-injection buses where the paper counts
  33 (our count includes bus 610, the transformer's secondary).
- **Why our figures are so much lower than the paper's.** Predicting every node's
  training mean with no measurement at all already gives ν of the order of the paper's
  P2N2 figure (see the mean baseline), so the paper's networks learned little beyond
  the mean. Ours are trained on the normalized errors with fresh measurement noise every
  epoch, start from the masked least-squares map (so they are never worse than a linear
  estimator) and stop early on a validation split.
- **Why WLS trails the networks here.** The simulated substation holds bus 149 at exactly
  1.0 p.u. (a stiff source, as in the paper's setup). The networks learn that constant from
  the training year; WLS knows the feeder's voltage level only through the PMU magnitudes
  (sigma 0.33 %), which shifts every node together (see the profile figures) and dominates
  its ν. With a substation voltage that moves (an on-load tap changer) the networks would
  lose that prior too; we have not simulated one.
- **Our P2N2.** Built from the paper's rules with three changes, each measured against
  the paper's form in the session that chose it. (1) The *node* depth rule: a node stops
  at its own eccentricity inside its partitions (plus the hop into and out of the
  hidden layers), not at its partition's diameter, which keeps every measurement of its
  partitions in its view and prunes far more: on this feeder the two deep partitions
  hold almost every bus, so the paper's rule saves only a few percent. (2) The linear
  input-to-output path every network starts from (the least-squares map, so that a
  network is never worse than a linear estimator) stays inside each node's partitions,
  as the paper's separability argument has it, and the *boundary readout* passes on the
  estimate of the PMU-bus voltages. (3) A rank-16 *bridge* carries the rest across the
  cut: what the measurements of one partition say about the current through the PMU bus.
  `dsse describe models/ieee123` prints the counts under both depth rules.
- **Topology.** The code finds four partitions at the PMU vertex cut (bus 60 separates
  three laterals) with diameters 16, 18, 5 and 2 hops, hence 18 layers. The paper's "14"
  and "11" match the distance from each area's PMU to its farthest bus (14 from bus 149;
  10 from bus 60 here, 11 if bus 160 were kept apart from bus 60), not the diameter.
- **WLS.** Our WLS eliminates zero injections and delta-load structure exactly, weights
  the PMU phasors with their correlated rectangular covariance, and runs in
  milliseconds rather than seconds. In scenario 3 the 14 removed loads leave the
  feeder unobservable, as in the paper: WLS names the nodes and does not answer.
"""
