"""Depth maps of a dense workspace against its own sparse points: a real-image check without dense GT.

    python benchmarks/sparse_depth_check.py WORKSPACE [WORKSPACE ...] [--kind photometric|geometric] [--json OUT]

For every registered image of ``WORKSPACE/sparse`` (the undistorted PINHOLE model that ``ibmvs reconstruct``
writes) and every triangulated point in its track, the point's z-depth in that camera is compared with the
depth map ``WORKSPACE/stereo/depth_maps/NAME.KIND.bin`` at the pixel it projects into (the pixel that contains
it; COLMAP's corner-origin convention). It prints, per workspace, the share of those points with a depth
estimate (> 0) and, of those, the share within 1 / 2 / 5 % relative error and the median relative error.

The sparse points are triangulated from feature matches, so they sit where the images are textured: this
is a check of the matcher on real images at its easy pixels, not a dense score. The points' own error
(the Lund door model: a median reprojection error of about 0.22 px) bounds what it can tell apart.
"""
from __future__ import annotations

import json
from pathlib import Path

import click
import numpy as np

from ibmvs.io.camera_models import split_params
from ibmvs.io.colmap import read_model
from ibmvs.io.dense import read_dense_map


def sparse_depth_errors(workspace: Path, kind: str = "photometric") -> tuple[np.ndarray, int]:
    """``(relative errors [N] of the points with an estimate, number of points projected)`` of one workspace."""
    model = read_model(workspace / "sparse")
    errors, projected = [], 0
    for image in model.images.values():
        cam = model.cameras[image.camera_id]
        if cam.model not in ("PINHOLE", "SIMPLE_PINHOLE"):
            raise click.UsageError(f"{workspace}: camera {cam.id} is {cam.model}, not an undistorted pinhole")
        fx, fy, cx, cy, _ = split_params(cam.model, cam.params)
        depth = read_dense_map(workspace / "stereo" / "depth_maps" / f"{image.name}.{kind}.bin")
        ids = np.unique(image.point3D_ids[image.point3D_ids >= 0])
        if ids.size == 0:
            continue
        X = np.stack([model.points3D[int(i)].xyz for i in ids])
        Xc = X @ image.rotation().T + image.tvec
        z = Xc[:, 2]
        front = z > 0
        u = fx * Xc[front, 0] / z[front] + cx
        v = fy * Xc[front, 1] / z[front] + cy
        col, row = np.floor(u * depth.shape[1] / cam.width).astype(int), np.floor(v * depth.shape[0] / cam.height).astype(int)
        inside = (col >= 0) & (col < depth.shape[1]) & (row >= 0) & (row < depth.shape[0])
        zt = z[front][inside]
        est = depth[row[inside], col[inside]]
        projected += int(zt.size)
        errors.append(np.abs(est[est > 0] - zt[est > 0]) / zt[est > 0])
    return (np.concatenate(errors) if errors else np.zeros(0)), projected


def summary(errors: np.ndarray, projected: int) -> dict:
    """Shares (percent) of the points with an estimate and, of those, under 1 / 2 / 5 %; the median (percent)."""
    n = errors.size
    share = lambda tol: round(100.0 * float((errors < tol).mean()), 2) if n else float("nan")  # noqa: E731
    return {"points": projected, "with_estimate": round(100.0 * n / projected, 2) if projected else float("nan"),
            "under_1": share(0.01), "under_2": share(0.02), "under_5": share(0.05),
            "median_rel_percent": round(100.0 * float(np.median(errors)), 3) if n else float("nan")}


@click.command()
@click.argument("workspaces", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--kind", type=click.Choice(["photometric", "geometric"]), default="photometric", show_default=True,
              help="Which depth maps of the workspace.")
@click.option("--json", "json_out", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Also write the summaries to this file.")
def main(workspaces, kind, json_out):
    report = {}
    for ws in workspaces:
        report[str(ws)] = summary(*sparse_depth_errors(ws, kind))
        r = report[str(ws)]
        click.echo(f"{ws}: {r['points']} points, {r['with_estimate']} % with an estimate; under 1 / 2 / 5 %: "
                   f"{r['under_1']} / {r['under_2']} / {r['under_5']}, median {r['median_rel_percent']} %")
    if json_out is not None:
        json_out.write_text(json.dumps(report, indent=1) + "\n")


if __name__ == "__main__":
    main()
