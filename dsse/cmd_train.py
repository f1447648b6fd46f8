"""``dsse train`` and ``dsse describe``: the neural estimators' commands.

torch is imported inside the command functions only, so importing this module (which
``dsse.cli`` does at start-up) costs nothing where torch is not installed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from dsse.cli import app, emit, fail, friendly


def describe_model_dir(model_dir: Path, scenario: str = "1", width: int | None = None,
                       ) -> dict[str, Any]:
    """Partitions, layers and parameter counts of P2N2, PAWNN and a dense network.

    Counts are of the network of ``width`` neurons per node (P2N2's design width when
    None) and, separately, of the linear input-to-output path each one carries: P2N2 as
    ``dsse train`` builds it (:data:`grid.topology.P2N2_DESIGN`), P2N2 under the paper's
    depth rule with the linear path over its whole receptive field, PAWNN, dense.
    """
    from grid.features import InputLayout
    from grid.feeder import Feeder
    from grid.measurements import load_scenario, make_plan
    from grid.topology import P2N2_DESIGN, Topology, layout_input_buses

    feeder = Feeder.load(model_dir)
    sc = load_scenario(scenario)
    plan = make_plan(feeder, sc)
    layout = InputLayout.from_plan(plan)
    width = int(P2N2_DESIGN["width"]) if width is None else width
    base = Topology.from_feeder(feeder, sc.pmu_buses)
    im = base.input_mask(layout_input_buses(feeder, plan, layout))
    variants = {
        "p2n2": ("p2n2", base.with_depth_rule(P2N2_DESIGN["depth_rule"]),
                 P2N2_DESIGN["skip"], int(P2N2_DESIGN["bridge_rank"])),
        "p2n2_paper_rule": ("p2n2", base.with_depth_rule("partition"), "field", 0),
        "pawnn": ("pawnn", base, "field", 0),
    }
    counts: dict[str, Any] = {}
    for key, (arch, topo, skip, rank) in variants.items():
        net = topo.parameter_count(arch, im, width, anchor=arch == "p2n2")
        lin = topo.linear_path_count(arch, im, skip, rank)
        counts[key] = {"network": net, "linear_path": lin, "total": net + lin,
                       "depth_rule": topo.depth_rule if arch == "p2n2" else None,
                       "linear_path_kind": skip, "bridge_rank": rank,
                       "active_nodes_per_layer": topo.active(arch).sum(axis=1).tolist()}
    dense = base.parameter_count("dense", im, width)
    lin_dense = base.linear_path_count("dense", im, "dense")
    counts["dense"] = {"network": dense, "linear_path": lin_dense, "total": dense + lin_dense}
    for key in ("p2n2", "p2n2_paper_rule"):
        counts[f"{key}_over_pawnn"] = {
            "network": round(counts[key]["network"] / counts["pawnn"]["network"], 4),
            "total": round(counts[key]["total"] / counts["pawnn"]["total"], 4),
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
    }


def _print_description(d: dict[str, Any]) -> None:
    typer.echo(f"feeder {d['feeder']}: {d['buses']} buses, {d['nodes']} nodes, PMUs at "
               f"{', '.join(d['pmu_buses']) or 'none'}; scenario {d['scenario']}: "
               f"{d['input_size']} inputs")
    typer.echo(f"{len(d['partitions'])} partitions (PMU vertex cut):")
    for k, p in enumerate(d["partitions"], start=1):
        buses = p["buses"]
        shown = ", ".join(buses[:12]) + (f", … ({len(buses)} buses)" if len(buses) > 12 else "")
        typer.echo(f"  {k}. diameter {p['diameter_hops']} hops (depth {p['depth']}), "
                   f"farthest bus from its PMU {p['pmu_eccentricity_hops']} hops, PMUs "
                   f"{', '.join(p['pmu_buses'])}: {shown}")
    typer.echo(f"layers: {d['layers']} (the deepest partition)")
    pc = d["parameters"]
    typer.echo(f"parameters at {d['width']} neuron(s) per node (network + linear path):")
    labels = {"p2n2": "p2n2 (node depth rule, partition linear path + bridge)",
              "p2n2_paper_rule": "p2n2 (the paper's depth rule, linear path over its field)",
              "pawnn": "pawnn", "dense": "dense"}
    for key, label in labels.items():
        c = pc[key]
        typer.echo(f"  {c['network']:>11,d} + {c['linear_path']:>8,d} = {c['total']:>11,d}  "
                   f"{label}")
    for key in ("p2n2", "p2n2_paper_rule"):
        r = pc[f"{key}_over_pawnn"]
        typer.echo(f"  {key} / pawnn: {r['network']:.3f} (network), {r['total']:.3f} (total)")


@app.command()
@friendly
def describe(
    model_dir: Annotated[Path, typer.Argument(help="Folder holding feeder.json.")],
    scenario: Annotated[str, typer.Option(help="Scenario: 1, 2, 3, a name or YAML.")] = "1",
    width: Annotated[int | None, typer.Option(help="Neurons per node (default: P2N2's "
                                              "design width).")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Print the PMU partitions, the layer count and the parameter counts."""
    if width is not None and width < 1:
        fail("--width must be at least 1")
    d = describe_model_dir(model_dir, scenario, width)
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
    as_plan: Annotated[bool, typer.Option(
        "--as-plan", help="Export as one more plan's model beside the folder's default "
        "(p2n2.<scenario>.onnx + manifest.<scenario>.json): the service picks it for "
        "snapshots of that plan.")] = False,
) -> None:
    """Train P2N2 or PAWNN on the simulated truth and export ONNX + manifest (calibrated)."""
    from dataclasses import replace

    from training.dataset import SPLITS, Dataset
    from training.export import export
    from training.train import QUICK, default_config

    if arch not in ("p2n2", "pawnn"):
        fail(f"--arch must be p2n2 or pawnn, got {arch!r}")
    if split not in SPLITS:
        fail(f"--split must be one of {', '.join(SPLITS)}, got {split!r}")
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
    if budget_s is not None:
        cfg = replace(cfg, max_seconds=budget_s if budget_s > 0 else None)
    ds = Dataset.load(model_dir, scenario)
    from training.train import train as run

    res = run(ds, cfg, progress=True, desc=f"train {arch} {ds.plan.scenario.name}")
    name = ds.plan.scenario.name
    onnx_path, man_path = export(res, out or model_dir,
                                 onnx_name=f"{arch}.{name}.onnx" if as_plan else None,
                                 manifest_name=f"manifest.{name}.json" if as_plan else None)
    m = res.metrics
    typer.echo(f"{arch} {ds.plan.scenario.name}: nu {m['nu']:.3g} pu^2, rmse {m['rmse_pu']:.3g} "
               f"pu, angle mae {m['va_mae_deg']:.3g} deg on {m['snapshots']} {m['split']} "
               f"snapshots; {res.model.n_params():,d} parameters; best epoch "
               f"{res.best_epoch} of {len(res.history) - 1} in {res.seconds:.0f} s")
    typer.echo(f"wrote {onnx_path} and {man_path}")


@app.command()
@friendly
def calibrate(
    model_dir: Annotated[Path, typer.Argument(help="Model folder (manifest and ONNX file).")],
    data: Annotated[Path | None, typer.Option(
        help="Folder whose truth/ the model was trained on (default: MODEL_DIR).")] = None,
    manifest: Annotated[str, typer.Option(help="The manifest's file name.")] = "manifest.json",
) -> None:
    """Fit an exported model's per-node sigmas and record its inputs' training range.

    Only the manifest changes (the network is kept as it is): split-conformal sigmas
    from the validation snapshots of the model's own split, factors for missing meters,
    and every input's training minimum and maximum for the out-of-range guard.
    """
    import numpy as np

    from training.calibrate import calibrate_folder

    cal = calibrate_folder(model_dir, data, manifest)
    sv = np.asarray(cal["sigma_vm_pu"])
    typer.echo(f"calibrated {model_dir / manifest} on {cal['rows']} validation snapshots: "
               f"sigma_vm_pu median {np.median(sv):.3g}, max {sv.max():.3g} p.u.; "
               f"10 meters missing: x{cal['missing_scale_vm'][-1]:.2f}")
