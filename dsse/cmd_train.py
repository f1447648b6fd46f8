"""``dsse train`` and ``dsse describe``: the neural estimators' commands.

torch is imported inside the command functions only, so importing this module (which
``dsse.cli`` does at start-up) costs nothing where torch is not installed.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Any

import typer

from dsse.cli import app, emit, fail, friendly

FIELD_BUDGET = 100_000_000
"""Largest :meth:`grid.topology.Topology.field_cost` ``dsse describe`` propagates for the
comparison networks' linear paths without ``--full`` (a few seconds here)."""


def describe_model_dir(model_dir: Path, scenario: str = "1", width: int | None = None,
                       reduce: str | None = None, max_layers: int | None = -1,
                       full: bool = False) -> dict[str, Any]:
    """Partitions, layers and parameter counts of P2N2, PAWNN and a dense network.

    Counts are of the network of ``width`` neurons per node (P2N2's design width when
    None) and, separately, of the linear input-to-output path each one carries: P2N2 as
    ``dsse train`` builds it (:data:`grid.topology.P2N2_DESIGN`), P2N2 under the paper's
    depth rule with the linear path over its whole receptive field, PAWNN, dense. All on
    the construction ``dsse train`` builds (``reduce`` and ``max_layers`` as the design
    unless given; ``max_layers`` None: no cap, -1: the design's). The comparisons'
    linear paths are counted where that is quick (:data:`FIELD_BUDGET`) or ``full``;
    else they are None.
    """
    from grid.features import InputLayout
    from grid.feeder import Feeder
    from grid.measurements import load_scenario, make_plan
    from grid.topology import P2N2_DESIGN, Construction, dense_parameter_count, layout_input_buses

    t0 = time.perf_counter()
    feeder = Feeder.load(model_dir)
    sc = load_scenario(scenario)
    plan = make_plan(feeder, sc)
    layout = InputLayout.from_plan(plan)
    width = int(P2N2_DESIGN["width"]) if width is None else width
    reduce = str(P2N2_DESIGN["reduce"]) if reduce is None else reduce
    cap = P2N2_DESIGN["max_layers"] if max_layers == -1 else max_layers
    base = Construction.from_feeder(feeder, sc.pmu_buses, "partition", reduce, cap)
    cols = layout_input_buses(feeder, plan, layout)
    im = base.input_mask(cols)
    design = base.with_depth_rule(P2N2_DESIGN["depth_rule"])
    variants = {
        "p2n2": ("p2n2", design, P2N2_DESIGN["skip"], int(P2N2_DESIGN["bridge_rank"])),
        "p2n2_paper_rule": ("p2n2", base, "field", 0),
        "pawnn": ("pawnn", base, "field", 0),
    }
    counts: dict[str, Any] = {}
    n_groups = len(set(base.map_input_buses(cols)))
    for key, (arch, cons, skip, rank) in variants.items():
        net = cons.parameter_count(arch, im, width, anchor=arch == "p2n2")
        # the comparisons' linear paths need every receptive field: skipped where large
        lin: int | None = None
        if key == "p2n2" or full or cons.core.field_cost(n_groups) <= FIELD_BUDGET:
            lin = cons.core.linear_path_count(arch, im, skip, rank, exact=key != "p2n2")
        counts[key] = {"network": net, "linear_path": lin,
                       "total": None if lin is None else net + lin,
                       "depth_rule": cons.core.depth_rule if arch == "p2n2" else None,
                       "linear_path_kind": skip, "bridge_rank": rank,
                       "active_nodes_per_layer": cons.core.active(arch).sum(axis=1).tolist()}
    n, n_in = feeder.n_nodes, layout.size
    dense = dense_parameter_count(n, n_in, base.n_layers, width)
    lin_dense = 2 * n * n_in
    counts["dense"] = {"network": dense, "linear_path": lin_dense, "total": dense + lin_dense}
    for key in ("p2n2", "p2n2_paper_rule"):
        both = counts[key]["total"] is not None and counts["pawnn"]["total"] is not None
        counts[f"{key}_over_pawnn"] = {
            "network": round(counts[key]["network"] / counts["pawnn"]["network"], 4),
            "total": round(counts[key]["total"] / counts["pawnn"]["total"], 4) if both
            else None,
        }
    info = base.describe()
    info.pop("depth_rule", None)
    return {
        "feeder": feeder.name,
        "scenario": sc.name,
        "input_size": layout.size,
        "width": width,
        **info,
        "parameters": counts,
        "seconds": round(time.perf_counter() - t0, 2),
    }


def _construction_problems(reduce: str | None, max_layers: int | None) -> list[str]:
    from grid.topology import REDUCE_MODES

    problems = []
    if reduce is not None and reduce not in REDUCE_MODES:
        problems.append(f"--reduce must be one of {', '.join(REDUCE_MODES)}, got {reduce!r}")
    if max_layers is not None and max_layers < 0:
        problems.append("--max-layers must be 0 (no cap) or more")
    return problems


def _print_description(d: dict[str, Any]) -> None:
    typer.echo(f"feeder {d['feeder']}: {d['buses']} buses, {d['nodes']} nodes, PMUs at "
               f"{', '.join(d['pmu_buses']) or 'none'}; scenario {d['scenario']}: "
               f"{d['input_size']} inputs")
    typer.echo(f"{len(d['partitions'])} partitions (PMU vertex cut):")
    for k, p in enumerate(d["partitions"], start=1):
        buses = p["buses"]
        shown = ", ".join(buses[:12]) + (f", … ({len(buses)} buses)" if len(buses) > 12 else "")
        if p.get("eliminated_buses"):
            shown += f" (+ {p['eliminated_buses']} eliminated)"
        typer.echo(f"  {k}. diameter {p['diameter_hops']} hops (depth {p['depth']}), "
                   f"farthest bus from its PMU {p['pmu_eccentricity_hops']} hops, PMUs "
                   f"{', '.join(p['pmu_buses'])}: {shown}")
    c = d["construction"]
    if c["reduced"]:
        typer.echo(f"zero-injection chains eliminated ({c['reduce']}): {c['buses_kept']} buses "
                   f"kept, {c['buses_eliminated']} eliminated ({c['nodes_eliminated']} nodes "
                   f"read through their chains' ends); the paper's construction: "
                   f"{c['layers_unreduced']} layers")
    else:
        typer.echo(f"no bus eliminated (reduce {c['reduce']}): the paper's construction")
    if c["hop_stride"] > 1:
        typer.echo(f"hop stride {c['hop_stride']}: {c['depth_hops']} hops deep, more than "
                   f"{c['max_layers']} layers at one hop a layer")
    typer.echo(f"layers: {d['layers']} (the deepest partition)")
    pc = d["parameters"]
    typer.echo(f"parameters at {d['width']} neuron(s) per node (network + linear path):")
    labels = {"p2n2": "p2n2 (node depth rule, partition linear path + bridge)",
              "p2n2_paper_rule": "p2n2 (the paper's depth rule, linear path over its field)",
              "pawnn": "pawnn", "dense": "dense"}
    for key, label in labels.items():
        c = pc[key]
        if c["linear_path"] is None:
            typer.echo(f"  {c['network']:>11,d} + {'?':>8} = {'?':>11}  {label} (linear path "
                       "not counted: --full)")
            continue
        typer.echo(f"  {c['network']:>11,d} + {c['linear_path']:>8,d} = {c['total']:>11,d}  "
                   f"{label}")
    for key in ("p2n2", "p2n2_paper_rule"):
        r = pc[f"{key}_over_pawnn"]
        total = "?" if r["total"] is None else f"{r['total']:.3f}"
        typer.echo(f"  {key} / pawnn: {r['network']:.3f} (network), {total} (total)")


@app.command()
@friendly
def describe(
    model_dir: Annotated[Path, typer.Argument(help="Folder holding feeder.json.")],
    scenario: Annotated[str, typer.Option(help="Scenario: 1, 2, 3, a name or YAML.")] = "1",
    width: Annotated[int | None, typer.Option(help="Neurons per node (default: P2N2's "
                                              "design width).")] = None,
    reduce: Annotated[str | None, typer.Option(
        help="Eliminate zero-injection chains: auto (where the paper's construction would "
             "exceed --max-layers), chains or none.")] = None,
    max_layers: Annotated[int | None, typer.Option(
        help="Most hidden layers before connections span several hops (0: no cap).")] = None,
    full: Annotated[bool, typer.Option(
        help="Count the comparison networks' linear paths however long it takes.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Print the PMU partitions, the layer count and the parameter counts."""
    problems = _construction_problems(reduce, max_layers)
    if width is not None and width < 1:
        problems.append("--width must be at least 1")
    if problems:
        fail("; ".join(problems))
    cap = -1 if max_layers is None else (None if max_layers == 0 else max_layers)
    d = describe_model_dir(model_dir, scenario, width, reduce, cap, full)
    if as_json:
        emit(d)
    else:
        _print_description(d)


@app.command()
@friendly
def train(
    model_dir: Annotated[Path, typer.Argument(help="Folder with feeder.json and truth/.")],
    scenario: Annotated[str, typer.Option(help="Scenario: 1, 2, 3, a name or YAML.")] = "1",
    arch: Annotated[str, typer.Option(help="p2n2 or pawnn.")] = "p2n2",
    quick: Annotated[bool, typer.Option(help="A few epochs on a few thousand snapshots.")
                     ] = False,
    out: Annotated[Path | None, typer.Option(help="Output folder (default: MODEL_DIR).")
                   ] = None,
    split: Annotated[str, typer.Option(help="random, chronological or all.")] = "random",
    width: Annotated[int | None, typer.Option(help="Neurons per node.")] = None,
    epochs: Annotated[int | None, typer.Option(help="Maximum epochs.")] = None,
    seed: Annotated[int, typer.Option(help="Seed of split, noise and weights.")] = 0,
    threads: Annotated[int, typer.Option(
        help="torch threads (1 is fastest on a shared 2-core machine).")] = 1,
    budget_s: Annotated[float | None, typer.Option(
        "--budget-s", help="Stop training after this many seconds (default 200).")] = None,
    reduce: Annotated[str | None, typer.Option(
        help="Eliminate zero-injection chains: auto (where the paper's construction would "
             "exceed --max-layers), chains or none.")] = None,
    max_layers: Annotated[int | None, typer.Option(
        help="Most hidden layers before connections span several hops (0: no cap; "
             "default 40).")] = None,
    as_plan: Annotated[bool, typer.Option(
        "--as-plan", help="Export as one more plan's model beside the folder's default "
        "(p2n2.<scenario>.onnx + manifest.<scenario>.json): the service picks it for "
        "snapshots of that plan.")] = False,
    scheduler: Annotated[str | None, typer.Option(
        help="Dask scheduler address: train on one of its workers (which must see "
        "MODEL_DIR at the same path), export here.")] = None,
) -> None:
    """Train P2N2 or PAWNN on the simulated truth and export ONNX + manifest (calibrated).

    With ``--scheduler`` the training runs as one task on the Dask cluster, as
    ``dsse simulate --scheduler`` sends its chunks there: one ``dsse train`` per feeder
    spreads many feeders over the cluster's workers.
    """
    from dataclasses import replace

    from training.dataset import SPLITS, Dataset
    from training.export import export
    from training.train import QUICK, default_config

    if arch not in ("p2n2", "pawnn"):
        fail(f"--arch must be p2n2 or pawnn, got {arch!r}")
    if split not in SPLITS:
        fail(f"--split must be one of {', '.join(SPLITS)}, got {split!r}")
    problems = _construction_problems(reduce, max_layers)
    if problems:
        fail("; ".join(problems))
    cfg = default_config(arch)
    cfg = replace(cfg, split=split, seed=seed, threads=threads)
    if quick:
        cfg = replace(cfg, **QUICK)
    if width is not None:
        if width < 1:
            fail("--width must be at least 1")
        cfg = replace(cfg, model=replace(cfg.model, width=width))
    if epochs is not None:
        cfg = replace(cfg, epochs=max(1, epochs))
    if reduce is not None:
        cfg = replace(cfg, model=replace(cfg.model, reduce=reduce))
    if max_layers is not None:
        cfg = replace(cfg, model=replace(cfg.model, max_layers=max_layers or None))
    if budget_s is not None:
        cfg = replace(cfg, max_seconds=budget_s if budget_s > 0 else None)
    if scheduler:
        res = _train_on_cluster(scheduler, model_dir, scenario, cfg, arch)
    else:
        ds = Dataset.load(model_dir, scenario)
        from training.train import train as run

        res = run(ds, cfg, progress=True, desc=f"train {arch} {ds.plan.scenario.name}")
    name = res.dataset.plan.scenario.name
    onnx_path, man_path = export(res, out or model_dir,
                                 onnx_name=f"{arch}.{name}.onnx" if as_plan else None,
                                 manifest_name=f"manifest.{name}.json" if as_plan else None)
    m = res.metrics
    typer.echo(f"{arch} {name}: nu {m['nu']:.3g} pu^2, rmse {m['rmse_pu']:.3g} "
               f"pu, angle mae {m['va_mae_deg']:.3g} deg on {m['snapshots']} {m['split']} "
               f"snapshots; {res.model.n_params():,d} parameters; best epoch "
               f"{res.best_epoch} of {len(res.history) - 1} in {res.seconds:.0f} s; "
               f"{res.model.n_layers} layers on {res.model.n_core:,d} of "
               f"{res.model.n_nodes:,d} nodes")
    where = f" on the Dask cluster at {scheduler}" if scheduler else ""
    typer.echo(f"wrote {onnx_path} and {man_path}{where}")


@app.command()
@friendly
def scale(
    model_dirs: Annotated[list[Path], typer.Argument(help="Model folders (feeder.json, and "
                                                          "truth/ to train).")],
    out: Annotated[Path, typer.Option(help="Report path without suffix (.md and .json).")]
        = Path("reports/scale"),
    scenario: Annotated[str, typer.Option(help="Scenario: 1, 2, 3, a name or YAML.")] = "1",
    train: Annotated[bool, typer.Option(help="Train a quick P2N2 where there is a truth.")]
        = True,
) -> None:
    """Tabulate P2N2's construction, parameters and training time against feeder size."""
    import sys

    from training.scale import scale_table

    command = "dsse scale " + " ".join(sys.argv[2:]) if len(sys.argv) > 2 else "dsse scale"
    rows = scale_table(model_dirs, out, scenario, train, command)
    for r in rows:
        typer.echo(f"{r['feeder']}: {r['nodes']:,d} nodes, {r['layers']} layers (paper "
                   f"{r['layers_paper']}), {r['params_total']:,d} parameters, describe "
                   f"{r['describe_s']} s" + (f", train --quick {r['train_quick_s']} s, nu "
                                             f"{r['nu']:.3g}" if "nu" in r else ""))
    typer.echo(f"wrote {out.with_suffix('.md')} and {out.with_suffix('.json')}")


@app.command()
@friendly
def calibrate(
    model_dir: Annotated[Path, typer.Argument(help="Model folder (manifest and ONNX file).")],
    data: Annotated[Path | None, typer.Option(
        help="Folder whose truth/ the model was trained on (default: MODEL_DIR).")] = None,
    manifest: Annotated[str, typer.Option(help="The manifest's file name.")] = "manifest.json",
    years: Annotated[int, typer.Option(
        min=0, help="Calibration years: the data folder's conditions with profile seeds + 2, "
                    "+ 3, ... (simulated into DATA/calibration/ when absent); 0: the "
                    "validation snapshots.")] = 3,
) -> None:
    """Fit an exported model's per-node sigmas and record its inputs' training range.

    Only the manifest changes (the network is kept as it is): split-conformal sigmas
    from held-out snapshots (by default three calibration years, simulated years the
    network never saw, so that the sigmas hold for a new year; ``--years 0``: the
    validation snapshots of the model's own split), factors for missing meters, and every
    input's training minimum and maximum for the out-of-range guard.
    """
    import numpy as np

    from training.calibrate import calibrate_folder

    cal = calibrate_folder(model_dir, data, manifest, years=years, progress=True)
    sv = np.asarray(cal["sigma_vm_pu"])
    where = (f"calibration years (seeds {', '.join(str(s) for s in cal['year_seeds'])})"
             if years else "validation snapshots")
    typer.echo(f"calibrated {model_dir / manifest} on {cal['rows']} snapshot draws of {where}: "
               f"sigma_vm_pu median {np.median(sv):.3g}, max {sv.max():.3g} p.u.; "
               f"10 meters missing: x{cal['missing_scale_vm'][-1]:.2f}")


def _train_on_cluster(scheduler: str, model_dir: Path, scenario: str, cfg: Any,
                      arch: str) -> Any:
    """Train on a worker of the Dask cluster at ``scheduler``; the result rebuilt here.

    The worker loads the truth from ``model_dir`` and sends back the weights, the history
    and the normalization, as a worker process of :func:`training.train.train_parallel`
    does; the result equals what training here gives.
    """
    from distributed import Client

    from training.train import TrainJob, _result_of, _run_job

    job = TrainJob(str(Path(model_dir).resolve()), scenario, cfg, f"train {arch} {scenario}")
    with Client(scheduler) as client:
        payload = client.submit(_run_job, job, pure=False).result()
    return _result_of(job, payload, None)
