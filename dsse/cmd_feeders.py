"""``dsse feeder-table``: the public OpenDSS test feeders through import, simulate and WLS."""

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
