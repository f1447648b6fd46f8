"""Feeder commands: the public test feeders' table, and a generated feeder.

``dsse feeder-table`` takes the public test feeders through import, simulate and WLS;
``dsse synthetic-feeder`` imports a generated all-three-phase feeder into a model folder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dsse.cli import app, emit, friendly


@app.command("feeder-table")
@friendly
def feeder_table_cmd(
    shared: Annotated[Path, typer.Option(help="Folder of the OpenDSS test feeders.")] = Path(
        "../shared/feeders"),
    out: Annotated[Path, typer.Option(help="Where the model folders go.")] = Path(
        "data/feeders"),
    table: Annotated[Path, typer.Option(help="Markdown table to write (JSON beside it).")] = Path(
        "reports/feeders.md"),
    steps: Annotated[int, typer.Option(help="15-minute steps to simulate per feeder.")] = 96,
    only: Annotated[list[str] | None, typer.Option(help="Only these feeders (repeat).")] = None,
) -> None:
    """Import, simulate and check every known test feeder; write the README's table."""
    from training.feeder_table import feeder_table, rows_json, write_table

    rows = feeder_table(shared, out, steps, only)
    if not rows:
        raise typer.BadParameter(f"no known feeder under {shared}")
    write_table(rows, table)
    emit(rows_json(rows))


@app.command("synthetic-feeder")
@friendly
def synthetic_feeder_cmd(
    out: Annotated[Path, typer.Argument(help="Model folder to write (feeder.json, source/).")],
    buses: Annotated[int, typer.Option(help="Buses, the source bus included.")] = 121,
    loads: Annotated[int, typer.Option(help="Single-phase loads (at most 3 a bus).")] = 237,
    seed: Annotated[int, typer.Option(help="Layout and load seed.")] = 121,
) -> None:
    """Generate an all-three-phase radial feeder as OpenDSS and import it into OUT.

    PMUs sit at the source and at the bus halfway to the farthest bus. The folder is a
    model folder like any other: ``dsse simulate OUT``, then ``dsse bench --only wls
    --feeder OUT``.
    """
    from training.synthetic import import_synthetic_feeder

    f = import_synthetic_feeder(out, n_buses=buses, n_loads=loads, seed=seed)
    typer.echo(f"wrote {out / 'feeder.json'}: {f.n_nodes} nodes, {len(f.bus_names)} buses, "
               f"{len(f.loads)} loads, {len(f.zero_injection_buses)} zero-injection buses, "
               f"PMUs at {', '.join(p.bus for p in f.pmus)}")
