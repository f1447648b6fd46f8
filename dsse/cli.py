"""The ``dsse`` command line: one program for the data pipeline, estimation and serving.

Training commands import torch and OpenDSS lazily, so ``dsse serve`` and ``dsse estimate``
run where only the service's dependencies are installed.
"""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from grid.errors import DsseError

app = typer.Typer(
    name="dsse",
    help="Three-phase distribution system state estimation: P2N2 and WLS.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

F = TypeVar("F", bound=Callable[..., Any])
# what the training extra installs: a command missing one of these runs on a serve-only
# install, and says so in one line
TRAINING_MODULES = frozenset({"torch", "onnx", "onnxscript", "opendssdirect", "demandlib",
                              "pandas", "dask", "distributed", "matplotlib", "pvlib"})


def fail(message: str, code: int = 1) -> None:
    """Print one red line to stderr and exit."""
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code)


def friendly(fn: F) -> F:
    """Turn the project's errors into one red line and exit code 1."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except DsseError as exc:
            fail(str(exc))
        except FileNotFoundError as exc:
            fail(f"file not found: {exc.filename}")
        except ModuleNotFoundError as exc:
            top = (exc.name or "").split(".")[0]
            if top not in TRAINING_MODULES:
                raise
            fail(f"'dsse {fn.__name__.removesuffix('_cmd').replace('_', '-')}' needs the "
                 f"training tools ({top} is not installed): run 'make install' (or pip "
                 "install -e '.[train]')")
        return None

    return wrapper  # type: ignore[return-value]


def emit(obj: Any) -> None:
    """Print a JSON document to stdout."""
    sys.stdout.write(json.dumps(obj, indent=1) + "\n")


@app.command("import-feeder")
@friendly
def import_feeder_cmd(
    dss_file: Annotated[Path, typer.Argument(help="Entry OpenDSS file of a radial feeder.")],
    pmu: Annotated[list[str], typer.Option("--pmu", help="Bus with a PMU (repeat).")],
    out: Annotated[Path, typer.Option("--out", help="Folder to write feeder.json into.")],
    name: Annotated[str | None, typer.Option(help="Feeder name (default: circuit name).")] = None,
) -> None:
    """Compile an OpenDSS feeder and write DIR/feeder.json for the estimators."""
    from grid.feeder import Feeder
    from training.opendss import import_feeder, write_feeder

    doc = import_feeder(dss_file, pmu, name=name)
    path = write_feeder(doc, out)
    f = Feeder(doc)
    typer.echo(f"wrote {path}: {f.n_nodes} nodes, {len(f.bus_names)} buses, {len(f.loads)} loads, "
               f"{len(f.zero_injection_buses)} zero-injection buses, PMUs at "
               f"{', '.join(p.bus for p in f.pmus)}")


@app.command()
@friendly
def simulate(
    model_dir: Annotated[Path, typer.Argument(help="Folder holding feeder.json.")],
    snapshots: Annotated[int | None, typer.Option(help="Steps from the year's start.")] = None,
    conditions: Annotated[str | None, typer.Option(
        help="Start from a preset: lab (fixed source, controls off, no PV) or field "
             "(source 0.95-1.05 p.u., controls acting, PV 30%).")] = None,
    seed: Annotated[int | None, typer.Option(help="Seed of loads, source drift, clouds.")] = None,
    sigma: Annotated[float | None, typer.Option(help="Load variability (0.25 = 25%).")] = None,
    loads: Annotated[str | None, typer.Option(
        help="bdew, or feeder (its own loadshapes where a load has one).")] = None,
    source: Annotated[str | None, typer.Option(
        help="fixed (the feeder's Vsource pu) or profile (daily shape + drift).")] = None,
    source_min: Annotated[float | None, typer.Option(help="Source band low, p.u.")] = None,
    source_max: Annotated[float | None, typer.Option(help="Source band high, p.u.")] = None,
    controls: Annotated[str | None, typer.Option(
        help="off, or static (regulators, LTCs, capacitors act every step).")] = None,
    pv_share: Annotated[float | None, typer.Option(
        help="PV capacity as a share of peak load (0 = none).")] = None,
    latitude: Annotated[float | None, typer.Option(help="PV site latitude.")] = None,
    longitude: Annotated[float | None, typer.Option(help="PV site longitude.")] = None,
    workers: Annotated[int | None, typer.Option(help="Local worker processes.")] = None,
    scheduler: Annotated[str | None, typer.Option(help="Dask scheduler address.")] = None,
) -> None:
    """Simulate a year of 15-minute power flows and write the truth under DIR/truth.

    The conditions are read from DIR/conditions.json (the lab setting where there is
    none); options override them and are written back, so a later run repeats the year.
    """
    from training.conditions import resolve_conditions, save_conditions
    from training.simulate import simulate as run

    cond, changed = resolve_conditions(
        model_dir, conditions, seed=seed, sigma=sigma, loads=loads, source=source,
        source_min_pu=source_min, source_max_pu=source_max, controls=controls,
        pv_share=pv_share, latitude_deg=latitude, longitude_deg=longitude)
    if changed:
        save_conditions(model_dir, cond)
    truth = run(model_dir, snapshots=snapshots, conditions=cond, workers=workers,
                scheduler=scheduler)
    ops = truth.metadata["operations"]
    typer.echo(f"simulated {truth.steps} steps in {truth.metadata['elapsed_s']:.1f} s "
               f"({'lab' if cond.is_lab else 'field'} conditions; "
               f"{ops['tap_operations']} tap and {ops['capacitor_operations']} capacitor "
               f"operations) -> {model_dir / 'truth'}")


@app.command()
@friendly
def snapshot(
    model_dir: Annotated[Path, typer.Argument(help="Folder holding feeder.json.")],
    scenario: Annotated[str, typer.Option(help="Scenario: 1, 2, 3, a name or a YAML file.")],
    index: Annotated[int, typer.Option(help="15-minute step of the year (0..35039).")],
    seed: Annotated[int, typer.Option(help="Noise seed.")] = 0,
    noiseless: Annotated[bool, typer.Option(help="Draw no noise.")] = False,
    with_truth: Annotated[bool, typer.Option(help="Add the true voltages.")] = False,
    profile_seed: Annotated[int, typer.Option(help="Seed of the load profiles.")] = 0,
) -> None:
    """Print one measurement snapshot as JSON (the body the service accepts)."""
    from training.snapshots import make_snapshot

    emit(make_snapshot(model_dir, scenario, index, seed=seed, noiseless=noiseless,
                       with_truth=with_truth, profile_seed=profile_seed))


@app.command()
@friendly
def bench(
    only: Annotated[list[str] | None, typer.Option(help="Run only these figures (repeat).")] = None,
    model_dir: Annotated[Path, typer.Option(help="Model folder.")] = Path("models/ieee123"),
    feeder: Annotated[Path | None, typer.Option(
        help="An imported, simulated feeder folder: the wls group measures it (median "
             "over its scenario-1 snapshots).")] = None,
) -> None:
    """Measure the performance figures and print them as one JSON object."""
    from dsse.bench import run_benches

    emit(run_benches(model_dir, only or [], feeder=feeder))


def _register_optional() -> None:
    """Attach the commands of the other areas (estimation, training, serving)."""
    import importlib

    for mod in ("dsse.cmd_estimate", "dsse.cmd_train", "dsse.cmd_reproduce", "dsse.cmd_serve",
                "dsse.cmd_feeders", "dsse.cmd_screenshot"):
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name != mod:
                raise


_register_optional()


def main() -> None:  # pragma: no cover
    """Entry point."""
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
