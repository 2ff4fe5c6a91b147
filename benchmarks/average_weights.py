"""Average the weights of several checkpoints of one run into one checkpoint.

    python benchmarks/average_weights.py OUT.pt CKPT CKPT [CKPT ...] [--weights 0.25,0.75]

The shipped weights of 2026-12-22 (third lease) are the mean of three stage-2 checkpoints of one
run (steps 2700, 4800 and 5400): each single checkpoint of a constant-lr run moves a lot between
validations, their mean less (benchmarks/README.md has the figures). Those of the third 2026-12-24
lease are the mean of the weights before and of their 640x480 continuation. ``--weights`` gives
each checkpoint its share (positive, summing to 1) for points elsewhere on such a line. See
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
@click.option("--weights", default=None, help="Comma-separated shares, one per checkpoint (default: equal).")
def main(out, checkpoints, weights):
    if len(checkpoints) < 2:
        raise click.UsageError("give at least two checkpoints to average")
    try:
        shares = None if weights is None else [float(w) for w in weights.split(",")]
    except ValueError:
        raise click.UsageError(f"--weights: not a list of numbers: {weights!r}") from None
    try:
        payload = average_checkpoints(checkpoints, shares)
    except InputError as exc:
        click.echo(f"error: {exc}", err=True)
        sys.exit(2)
    write_checkpoint(out, payload)
    click.echo(f"{out}: {'weighted ' if shares else ''}mean of {len(checkpoints)} checkpoints")


if __name__ == "__main__":
    main()
