"""A run's checkpoint in half precision, to bring back from the GPU machine or to ship.

    python benchmarks/export_weights.py RUN_DIR OUT.pt [--files final.pt,last.pt]

Takes the first of ``--files`` that exists in RUN_DIR (default: ``final.pt``, else ``last.pt``, where a
run paused by its time budget stops) and writes :func:`ibmvs.model.half_precision_copy` of it to OUT
atomically: the network config, the weights in float16, step and stage, and the file it came from.
"""
from __future__ import annotations

import sys
from pathlib import Path

import click

from ibmvs.errors import InputError
from ibmvs.model import half_precision_copy, write_checkpoint


@click.command()
@click.argument("run_dir", type=click.Path(file_okay=False, path_type=Path))
@click.argument("out", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--files", default="final.pt,last.pt", show_default=True,
              help="Checkpoint names tried in this order.")
def main(run_dir, out, files):
    names = [n.strip() for n in files.split(",") if n.strip()]
    found = next((run_dir / n for n in names if (run_dir / n).is_file()), None)
    if found is None:
        click.echo(f"error: {run_dir}: none of {', '.join(names)}", err=True)
        sys.exit(2)
    try:
        payload = half_precision_copy(found)
    except InputError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    write_checkpoint(out, payload)
    click.echo(f"exported {found} step {payload.get('step')} -> {out}")


if __name__ == "__main__":
    main()
