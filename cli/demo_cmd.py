"""``ibmvs demo``: the quickest end-to-end check of an installation."""
from __future__ import annotations

from pathlib import Path

import click

from ibmvs.reconstruct.demo import DemoConfig, run_demo


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise click.BadParameter(f"expected WxH, got {text!r}") from None
    return w, h


@click.command("demo")
@click.option("--out", type=click.Path(path_type=Path), default=Path("ibmvs_demo"), show_default=True,
              help="Folder for the generated scene, the cloud and the workspace.")
@click.option("--kind", type=click.Choice(["object", "room"]), default="object", show_default=True)
@click.option("--views", type=int, default=6, show_default=True)
@click.option("--size", default="192x144", show_default=True, help="Image size WxH.")
@click.option("--seed", type=int, default=2026, show_default=True)
@click.option("--iters", type=int, default=8, show_default=True)
@click.option("--num-src", type=int, default=3, show_default=True)
@click.option("--device", default="auto", show_default=True)
@click.option("--weights", type=click.Path(path_type=Path), default=None)
def command(out, kind, views, size, seed, iters, num_src, device, weights):
    """Render a small synthetic scene, reconstruct it with the shipped weights, score the cloud."""
    run_demo(DemoConfig(out=out, kind=kind, views=views, size=_size(size), seed=seed, iters=iters, num_src=num_src,
                        device=device, weights=weights), log=lambda m: click.echo(m, err=True))
