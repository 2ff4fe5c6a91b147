"""Average the weights of several checkpoints of one run into one checkpoint.

    python benchmarks/average_weights.py OUT.pt CKPT CKPT [CKPT ...]

The shipped weights of 2026-12-22 (third lease) are the mean of three stage-2 checkpoints of one
run (steps 2700, 4800 and 5400): each single checkpoint of a constant-lr run moves a lot between
validations, their mean less (benchmarks/README.md has the figures). See
:func:`ibmvs.model.average_checkpoints` for what must match; OUT is written atomically.
"""
from __future__ import annotations

import sys

import click

from ibmvs.errors import InputError
from ibmvs.model import average_checkpoints, write_checkpoint


@click.command()
@click.argument("out", type=click.Path(dir_okay=False))
@click.argument("checkpoints", nargs=-1, required=True)
def main(out, checkpoints):
    if len(checkpoints) < 2:
        raise click.UsageError("give at least two checkpoints to average")
    try:
        payload = average_checkpoints(checkpoints)
    except InputError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    write_checkpoint(out, payload)
    click.echo(f"{out}: mean of {len(checkpoints)} checkpoints")


if __name__ == "__main__":
    main()
