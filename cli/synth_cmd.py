"""``ibmvs synth``: render a synthetic scene and write it as a COLMAP workspace with ground truth."""
from __future__ import annotations

import re
import sys
from pathlib import Path

import click

from ibmvs.errors import InputError


def _parse_size(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text)
    if not m:
        raise InputError(f"--size: expected WIDTHxHEIGHT such as 640x480, not {text!r}")
    return int(m.group(1)), int(m.group(2))


@click.command("synth")
@click.option("--out", "out", required=True, type=click.Path(file_okay=True, dir_okay=True), help="Output folder (created).")
@click.option("--kind", default="object", show_default=True, help="object (DTU-like ring) or room (ETH3D-like).")
@click.option("--views", default=10, show_default=True, type=int, help="Number of views.")
@click.option("--size", default="640x480", show_default=True, help="Image size WIDTHxHEIGHT.")
@click.option("--seed", default=0, show_default=True, type=int, help="Scene seed (>= 0).")
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda or cuda:N.")
@click.option("--supersample", default=1, show_default=True, type=int, help="Colour rays per pixel side (anti-aliasing).")
@click.option("--overwrite", is_flag=True, help="Write into a non-empty output folder.")
def command(out, kind, views, size, seed, device, supersample, overwrite):
    """Render a synthetic scene with exact ground truth and write it as a COLMAP scene:
    images/, sparse/0/ (PINHOLE cameras, poses, sparse points with tracks) and gt/ (depth maps as
    .pfm and .npy, points.ply, scene.json)."""
    from ibmvs.data.synthetic import SynthConfig, generate_scene, write_colmap_scene

    width, height = _parse_size(size)
    cfg = SynthConfig(kind=kind, num_views=views, width=width, height=height, seed=seed, supersample=supersample).validate()
    out_dir = Path(out)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: --out exists and is not a folder")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not overwrite:
        raise InputError(f"{out_dir}: --out is not empty (pass --overwrite to write into it)")
    from ibmvs.device import resolve_device

    dev = resolve_device(device.lower())
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{out_dir}: cannot create the output folder ({e.strerror})") from None
    with click.progressbar(length=views, label=f"rendering {views} {kind} views ({width}x{height}, {dev})", file=sys.stderr) as bar:
        scene = generate_scene(cfg, device=dev, progress=bar.update)
    with click.progressbar(length=views, label="writing", file=sys.stderr) as bar:
        write_colmap_scene(scene, out_dir, progress=bar.update)
    click.echo(f"wrote {out_dir}: {views} images, {scene.sparse.xyz.shape[0]} sparse points")
