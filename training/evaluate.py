"""Evaluation: every method on the same held-out snapshots, in one run.

Methods scored side by side on the *same* noisy test snapshots (the test noise stream of
the run's seed):

    mean    every node's training mean (no measurement used)
    ridge   a linear least-squares map from the same inputs to the same outputs
    wls     the three-phase WLS estimator (grid.wls) on the same measurements, including
            the zero injections; unobservable snapshots are counted, not scored
    pawnn   the physics-aware network (admittance mask in every layer)
    p2n2    the pruned physics-aware network
    auto    the service's answer (``service.policy``, method auto) from the exported and
            calibrated P2N2 and WLS, on the snapshots WLS is scored on

P2N2 also reports ``coverage_90``: the pooled share of node-phases whose true magnitude
lies within ±1.645 of its calibrated sigmas (the answer the service gives), with the
per-node shares' range (``coverage_90_node_min``/``max``) and the share of nodes within
0.80-0.97 (``coverage_90_nodes_ok``).

Each method reports ``nu`` (the paper's figure: mean over snapshots of the sum over
nodes of the squared magnitude error, p.u.^2), ``mae_pu``, ``rmse_pu``, ``max_pu``,
``va_mae_deg``, ``ms_per_snapshot`` (median time of one snapshot: onnxruntime with one
thread for the networks, the estimator itself for WLS) and ``params``.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from grid.errors import ConvergenceError, NotObservableError
from grid.estimate import Estimate
from grid.util import median_ms
from training.baselines import MeanBaseline, RidgeBaseline
from training.dataset import STREAM_TEST, STREAM_TRAIN, Dataset, Split
from training.simulate import Truth, simulate
from training.train import TrainResult, metrics, predict, test_inputs

UNOBSERVABLE_STOP = 50
"""WLS stops trying a test set whose first this many snapshots were all unobservable."""


def test_measurements(ds: Dataset, rows: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Channel values and sigmas of the test snapshots, the same draw the networks see."""
    from training.snapshots import truth_states

    rng = np.random.default_rng([int(seed), STREAM_TEST, 0])
    t = ds.truth
    return ds.plan.sample(np.asarray(t.voltages_pu[rows]), np.asarray(t.pmu_currents_a[rows]),
                          np.asarray(t.load_p_kw[rows]), np.asarray(t.load_q_kvar[rows]), rng,
                          states=truth_states(t, rows))


def evaluate_wls(ds: Dataset, rows: np.ndarray, seed: int, max_snapshots: int | None = None,
                 ) -> dict[str, Any]:
    """WLS on the test snapshots; metrics over those it could estimate.

    BLAS runs on one thread, as in the service: the estimator's small dense
    factorizations only lose time to threads on a shared machine.
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1):
        return _evaluate_wls(ds, rows, seed, max_snapshots)


def _evaluate_wls(ds: Dataset, rows: np.ndarray, seed: int, max_snapshots: int | None,
                  ) -> dict[str, Any]:
    from grid.wls import estimator_for

    rows = rows[:max_snapshots] if max_snapshots else rows
    vals, sig = test_measurements(ds, rows, seed)
    vm, va, ok = [], [], []
    unobservable = diverged = 0
    times: list[float] = []
    example_error = ""
    for k in range(len(rows)):
        ms = ds.plan.to_measurements(vals[k], sig[k])
        # the estimator of this snapshot's layout and state (taps, capacitors, switches),
        # built once per state and looked up outside the timing
        est = estimator_for(ds.feeder, ms)
        t0 = time.perf_counter()
        try:
            e = est.estimate(ms)
        except NotObservableError as exc:
            unobservable += 1
            example_error = example_error or str(exc)
            if unobservable >= UNOBSERVABLE_STOP and not ok:
                rows = rows[:k + 1]  # the layout is unobservable: no need to try them all
                break
            continue
        except ConvergenceError as exc:
            diverged += 1
            example_error = example_error or str(exc)
            continue
        times.append(time.perf_counter() - t0)
        vm.append(e.vm_pu)
        va.append(e.va_deg)
        ok.append(k)
    out: dict[str, Any] = {"snapshots": len(rows), "unobservable": unobservable,
                           "tried": len(rows),
                           "not_converged": diverged, "params": 0}
    if ok:
        vm_t, va_t = ds.targets(rows[ok])
        out.update(metrics(np.asarray(vm), vm_t, np.asarray(va), va_t))
        out["snapshots"] = len(rows)
        out["estimated"] = len(ok)
        out["ms_per_snapshot"] = statistics.median(times) * 1e3
    else:
        out.update({"nu": None, "estimated": 0, "ms_per_snapshot": None,
                    "reason": example_error})
    return out


def evaluate_served(ds: Dataset, rows: np.ndarray, seed: int, model: Any,
                    wls_max: int | None = 500, auto: bool = True) -> dict[str, dict[str, Any]]:
    """A model as the service runs it: P2N2's coverage and ``auto``'s figures.

    Args:
        ds: the dataset (the plan of the snapshots).
        rows: the test rows.
        seed: the test noise seed.
        model: the service's model (:class:`service.p2n2.P2N2Model`, or the feeder's
            :class:`service.registry.PlanModels`, which picks one per snapshot).
        wls_max: ``auto`` is scored on the first this many rows (WLS runs in it).
        auto: score ``auto`` too.

    Returns:
        ``{"p2n2": coverage figures, "auto": metrics and the methods it answered with}``.
    """
    from threadpoolctl import threadpool_limits

    from grid.calibration import Z_90, coverage_share
    from grid.errors import DsseError
    from service import policy

    vals, sig = test_measurements(ds, rows, seed)
    batch = [ds.plan.to_measurements(vals[k], sig[k]) for k in range(len(rows))]
    vm_t, va_t = ds.targets(rows)
    out: dict[str, dict[str, Any]] = {}
    ests = model.estimate_many(batch)
    for e in ests:
        if isinstance(e, DsseError):
            raise e
    out["p2n2"] = {"models": sorted({e.model["scenario"] for e in ests})}
    if ests and ests[0].sigma_vm_pu is not None:
        vm = np.stack([e.vm_pu for e in ests])
        sv = np.stack([e.sigma_vm_pu for e in ests])  # type: ignore[misc]
        pooled, per_node = coverage_share(vm - vm_t, sv, Z_90)
        out["p2n2"] |= {"coverage_90": pooled, "coverage_90_node_min": float(per_node.min()),
                       "coverage_90_node_max": float(per_node.max()),
                       "coverage_90_nodes_ok": float(((per_node >= 0.8)
                                                      & (per_node <= 0.97)).mean()),
                       "warned": sum(bool(e.warnings) for e in ests)}
    if not auto:
        return out
    n = len(rows) if not wls_max else min(wls_max, len(rows))
    with threadpool_limits(limits=1):
        outs = policy.estimate_outcomes(ds.feeder, model, batch[:n], "auto")
    ok = [k for k, o in enumerate(outs) if isinstance(o, Estimate)]
    if not ok:
        out["auto"] = {"nu": None, "snapshots": n, "estimated": 0}
        return out
    got = [outs[k] for k in ok]
    vm = np.stack([e.vm_pu for e in got])  # type: ignore[union-attr]
    va = np.stack([e.va_deg for e in got])  # type: ignore[union-attr]
    res = {**metrics(vm, vm_t[ok], va, va_t[ok]), "estimated": len(ok), "tried": n}
    used: dict[str, int] = {}
    warned: dict[str, int] = {}
    for e in got:
        used[e.method] = used.get(e.method, 0) + 1  # type: ignore[union-attr]
        for code in {w["code"] for w in e.warnings}:  # type: ignore[union-attr]
            warned[code] = warned.get(code, 0) + 1
    res["methods"] = used
    res["warned"] = warned
    if all(e.sigma_vm_pu is not None for e in got):  # type: ignore[union-attr]
        sv = np.stack([e.sigma_vm_pu for e in got])  # type: ignore[union-attr]
        res["coverage_90"] = coverage_share(vm - vm_t[ok], sv, Z_90)[0]
    p2 = np.stack([ests[k].vm_pu for k in ok])
    res["p2n2_nu_same_snapshots"] = float(((p2 - vm_t[ok]) ** 2).sum(axis=1).mean())
    out["auto"] = res
    return out


def _onnx_ms(res: TrainResult, x: np.ndarray) -> float:
    from training.export import INPUT_NAME, export_onnx, onnx_session

    with tempfile.TemporaryDirectory() as tmp:
        path = export_onnx(res.model, Path(tmp) / "m.onnx")
        sess = onnx_session(path, threads=1)
        one = np.asarray(x[:1], dtype=np.float32)
        return median_ms(lambda: sess.run(None, {INPUT_NAME: one}), 200, 10)


def evaluate_methods(ds: Dataset, split: Split, seed: int, nets: dict[str, TrainResult],
                     wls: bool = True, wls_max: int | None = None,
                     rows: np.ndarray | None = None, served: bool = True,
                     cal_years: Sequence[Truth] = ()) -> dict[str, dict[str, Any]]:
    """Every method on the same test rows (``split.test`` unless ``rows`` is given).

    The baselines are fitted on the split's training rows of ``ds`` (whose normalization
    the networks' training fitted); the networks are evaluated as trained. With
    ``served``, P2N2 is also exported and calibrated (on ``cal_years`` when given, see
    :func:`training.calibrate.calibrate`), and scored as the service runs it (its
    coverage; ``auto`` where ``wls``).
    """
    test = split.test if rows is None else rows
    x = test_inputs(ds, test, seed)
    vm_t, va_t = ds.targets(test)
    out: dict[str, dict[str, Any]] = {}
    tr_vm, tr_va = ds.targets(split.train)
    mean = MeanBaseline.fit(tr_vm, tr_va)
    vm, va = mean.predict(x)
    out["mean"] = {**metrics(vm, vm_t, va, va_t), "ms_per_snapshot": 0.0,
                   "params": int(2 * ds.feeder.n_nodes)}
    xn_tr = ds.inputs(split.train, seed=seed, stream=STREAM_TRAIN, epoch=0, normalized=True)
    ridge = RidgeBaseline.fit(xn_tr, tr_vm, tr_va)
    xn = ds.normalize(x)
    vm, va = ridge.predict(xn)
    one = xn[:1]
    out["ridge"] = {**metrics(vm, vm_t, va, va_t),
                    "ms_per_snapshot": median_ms(lambda: ridge.predict(one), 200, 10),
                    "params": int(ridge.weight.size)}
    if wls:
        out["wls"] = evaluate_wls(ds, test, seed, wls_max)
    for arch, res in nets.items():
        vm, va = predict(res.model, x)
        out[arch] = {**metrics(vm, vm_t, va, va_t), "ms_per_snapshot": _onnx_ms(res, x),
                     "params": int(res.model.n_params()),
                     "train_seconds": round(res.seconds, 1), "best_epoch": res.best_epoch}
    if served and "p2n2" in nets:
        from service.p2n2 import P2N2Model
        from training.export import export

        with tempfile.TemporaryDirectory() as tmp:
            _, man = export(nets["p2n2"], tmp, calibration_years=cal_years)
            model = P2N2Model(tmp, ds.feeder, manifest_path=man)
            got = evaluate_served(ds, test, seed, model, wls_max, auto=wls)
        out["p2n2"].update(got.get("p2n2", {}))
        if "auto" in got:
            out["auto"] = got["auto"]
            w = out.get("wls", {})
            if w.get("nu") is not None and w.get("estimated") == w.get("tried"):
                out["auto"]["wls_nu_same_snapshots"] = w["nu"]
    return out


def profile_along_feeder(ds: Dataset, row: int, seed: int, nets: dict[str, TrainResult],
                         phase: str = "a") -> dict[str, Any]:
    """Phase voltage magnitudes of one test snapshot along the buses: truth and estimates."""
    idx = [i for i, p in enumerate(ds.feeder.node_phase) if p == phase]
    rows = np.array([row])
    x = test_inputs(ds, rows, seed)
    vm_t, _ = ds.targets(rows)
    series: dict[str, list[float]] = {"truth": vm_t[0, idx].tolist()}
    for arch, res in nets.items():
        vm, _ = predict(res.model, x)
        series[arch] = vm[0, idx].tolist()
    try:
        from grid.wls import estimator_for

        vals, sig = test_measurements(ds, rows, seed)
        ms = ds.plan.to_measurements(vals[0], sig[0])
        series["wls"] = estimator_for(ds.feeder, ms).estimate(ms).vm_pu[idx].tolist()
    except (NotObservableError, ConvergenceError):
        pass
    return {"buses": [ds.feeder.node_bus[i] for i in idx], "row": int(row), "series": series}


def plot_profile(profile: dict[str, Any], title: str, path: Path) -> Path:
    """Fig. 8-10 of the paper: phase-A magnitude along the buses, truth and estimates."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(11, 4))
    x = np.arange(len(profile["buses"]))
    styles = {"truth": ("k", "-", 2.0), "wls": ("tab:blue", "--", 1.2),
              "pawnn": ("tab:orange", ":", 1.4), "p2n2": ("tab:red", "-.", 1.2)}
    for name, ys in profile["series"].items():
        c, ls, lw = styles.get(name, ("gray", "-", 1.0))
        ax.plot(x, ys, color=c, linestyle=ls, linewidth=lw, label=name.upper(), marker="." if
                name == "truth" else None, markersize=3)
    step = max(1, len(x) // 40)
    ax.set_xticks(x[::step])
    ax.set_xticklabels(profile["buses"][::step], rotation=90, fontsize=7)
    ax.set_xlabel("bus (phase a nodes, feeder order)")
    ax.set_ylabel("voltage magnitude (p.u.)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(ncol=4, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_error_distribution(errors: dict[str, np.ndarray], title: str, path: Path) -> Path:
    """Histogram of per-node magnitude errors of each method on the test snapshots."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    finite = np.concatenate([np.abs(e).ravel() for e in errors.values()])
    hi = float(np.quantile(finite, 0.999)) if finite.size else 1e-2
    bins = np.linspace(-hi, hi, 121)
    for name, e in errors.items():
        ax.hist(e.ravel(), bins=bins, histtype="step", density=True, label=name, linewidth=1.3)
    ax.set_yscale("log")
    ax.set_xlabel("magnitude error (p.u.)")
    ax.set_ylabel("density")
    ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def node_errors(ds: Dataset, rows: np.ndarray, seed: int, nets: dict[str, TrainResult],
                split: Split) -> dict[str, np.ndarray]:
    """Per-node magnitude errors of the baselines and networks on the test rows."""
    x = test_inputs(ds, rows, seed)
    vm_t, _ = ds.targets(rows)
    tr_vm, tr_va = ds.targets(split.train)
    out = {"mean": MeanBaseline.fit(tr_vm, tr_va).predict(x)[0] - vm_t}
    xn_tr = ds.inputs(split.train, seed=seed, stream=STREAM_TRAIN, epoch=0, normalized=True)
    out["ridge"] = RidgeBaseline.fit(xn_tr, tr_vm, tr_va).predict(ds.normalize(x))[0] - vm_t
    for arch, res in nets.items():
        out[arch] = predict(res.model, x)[0] - vm_t
    return out


def summary_rows(results: dict[str, Any], methods: Sequence[str]) -> list[list[str]]:
    """Rows of a markdown table of nu per scenario."""
    rows = []
    for sc, by_method in results.items():
        row = [sc]
        for m in methods:
            r = by_method.get(m, {})
            nu = r.get("nu")
            row.append("–" if nu is None else f"{nu:.3g}")
        rows.append(row)
    return rows


def evaluate_shipped(model_dir: str | Path, wls_max: int | None = 500,
                     manifest_name: str = "manifest.json",
                     data_dir: str | Path | None = None) -> dict[str, Any]:
    """Score a model folder's P2N2 (through onnxruntime), WLS, ``auto`` and the baselines.

    The held-out snapshots are the test rows of the split the model was trained with
    (kind and seed from its manifest), drawn with the test noise stream, so the figures
    are comparable with those of ``dsse reproduce``. ``auto`` is the service's answer
    (with every plan model of the folder, as the service loads them) on the snapshots
    WLS is scored on.

    Args:
        model_dir: the model folder.
        wls_max: WLS and ``auto`` on at most this many test snapshots.
        manifest_name: which of the folder's models (``manifest.<plan>.json``).
        data_dir: the folder whose truth the model was trained on (default ``model_dir``).

    Raises:
        DsseError: no manifest, or no truth and the feeder cannot be simulated.
        ModelError: the manifest's inputs do not match the scenario's plan.
    """
    import json

    from grid.errors import DsseError, ModelError
    from grid.measurements import Scenario
    from training.export import INPUT_NAME, onnx_session

    model_dir = Path(model_dir)
    man_path = model_dir / manifest_name
    if not man_path.is_file():
        raise DsseError(f"no {manifest_name} in {model_dir}: train or reproduce first")
    man = json.loads(man_path.read_text())
    training = man.get("training", {}) or {}
    repro = man.get("reproduce", {}) or {}
    kind = repro.get("split") or training.get("split") or "random"
    seed = int(repro.get("seed", training.get("seed", 0)))
    data = Path(data_dir) if data_dir is not None else model_dir
    try:
        truth = Truth.load(data, mmap=False)
    except DsseError:
        truth = simulate(data, progress=True)
    ds = Dataset.load(model_dir, Scenario.from_dict(man["scenario"]), truth=truth)
    ids = [i["id"] for i in man["inputs"]]
    if ids != list(ds.layout.ids):
        raise ModelError(f"{man_path}: its inputs are not the plan of scenario "
                         f"{man['scenario'].get('name')}")
    split = ds.split(kind, seed)
    ds.fit_normalization(split.train, seed)
    test = split.test if split.test.size else split.val
    x = test_inputs(ds, test, seed)
    vm_t, va_t = ds.targets(test)
    sess = onnx_session(model_dir / man["onnx"]["file"], threads=1)
    vm, va = sess.run(None, {INPUT_NAME: x})
    one = x[:1]
    out: dict[str, Any] = {"model": {"arch": man.get("arch"), "sha256": man["onnx"].get("sha256"),
                                     "split": kind, "seed": seed, "test_snapshots": int(test.size)}}
    out["p2n2"] = {**metrics(vm, vm_t, va, va_t),
                   "ms_per_snapshot": median_ms(lambda: sess.run(None, {INPUT_NAME: one}),
                                                200, 10),
                   "params": man.get("params")}
    tr_vm, tr_va = ds.targets(split.train)
    vm, va = MeanBaseline.fit(tr_vm, tr_va).predict(x)
    out["mean"] = metrics(vm, vm_t, va, va_t)
    xn_tr = ds.inputs(split.train, seed=seed, stream=STREAM_TRAIN, epoch=0, normalized=True)
    vm, va = RidgeBaseline.fit(xn_tr, tr_vm, tr_va).predict(ds.normalize(x))
    out["ridge"] = metrics(vm, vm_t, va, va_t)
    out["wls"] = evaluate_wls(ds, test, seed, wls_max)
    from service.p2n2 import P2N2Model
    from service.registry import load_entry

    # P2N2: this manifest's model; auto: the feeder's models as the service loads them
    alone = P2N2Model(model_dir, ds.feeder, manifest_path=man_path)
    served = evaluate_served(ds, test, seed, alone, wls_max, auto=False)
    entry = load_entry(model_dir, max_measurements=1_000_000)
    if entry.model is None:
        raise DsseError(f"{model_dir}: the service cannot load it: {entry.reason}")
    served["auto"] = evaluate_served(ds, test, seed, entry.model, wls_max)["auto"]
    out["p2n2"].update(served.get("p2n2", {}))
    if "auto" in served:
        out["auto"] = served["auto"]
        if out["wls"].get("nu") is not None:
            out["auto"]["wls_nu_same_snapshots"] = out["wls"]["nu"]
    return out
