"""``ibmvs eval``: accuracy of depth maps and point clouds against ground truth.

``ibmvs eval depth --pred DIR --gt DIR`` and ``ibmvs eval cloud --cloud RECON.ply --gt GT.ply``;
the definitions are in :mod:`ibmvs.eval.depth` and :mod:`ibmvs.eval.cloud`. Each prints a table,
or one JSON object with ``--json`` (NaN is written as ``null``).
"""
from __future__ import annotations

import dataclasses
import math

import click

from ibmvs.errors import InputError
from ibmvs.eval.cloud import DEFAULT_TOLERANCES, CloudEvalConfig, evaluate_cloud
from ibmvs.eval.depth import DEFAULT_THRESHOLDS, DepthEvalConfig, evaluate_depth_dirs
from ibmvs.io import strict_json


def _float_list(text: str, option: str) -> tuple[float, ...]:
    """``"0.01,0.02"`` -> ``(0.01, 0.02)``; InputError naming the option otherwise."""
    try:
        values = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise InputError(f"{option}: expected comma-separated numbers, got {text!r}") from None
    if not values:
        raise InputError(f"{option}: expected comma-separated numbers, got {text!r}")
    return values


def _pct(x) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{100 * x:.2f}%"


def _num(x, fmt: str = ".5f") -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, fmt)


def _print_table(header: list[str], rows: list[list[str]]) -> None:
    widths = [max(len(r[i]) for r in [header] + rows) for i in range(len(header))]

    def line(cells):  # first column left-aligned, numbers right-aligned
        return "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(cells, widths)))

    click.echo(line(header))
    click.echo("  ".join("-" * w for w in widths))
    for r in rows:
        click.echo(line(r))


@click.group(name="eval")
def command():
    """Evaluate depth maps or a point cloud against ground truth."""


@command.command("depth")
@click.option("--pred", "pred_dir", required=True, help="Folder of predicted depth maps (.bin, .pfm, .npy) or a COLMAP dense workspace.")
@click.option("--gt", "gt_dir", required=True, help="Folder of ground-truth depth maps (.bin, .pfm, .npy).")
@click.option("--kind", type=click.Choice(["geometric", "photometric"]), default="geometric", show_default=True, help="Which COLMAP dense map to read.")
@click.option("--thresholds", default=",".join(f"{t:g}" for t in DEFAULT_THRESHOLDS), show_default=True, help="Relative-error thresholds, comma-separated.")
@click.option("--resize", type=click.Choice(["nearest", "refuse"]), default="nearest", show_default=True, help="Predictions of another size than the GT: resize (nearest) or fail.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of a table.")
def depth(pred_dir, gt_dir, kind, thresholds, resize, as_json):
    """Relative depth error per view and overall (pixel-weighted).

    Views are matched by name across formats (DSC_1.JPG.geometric.bin matches DSC_1.pfm).
    Missing predictions (<= 0) count as wrong in the shares and are reported as 'missing'.
    """
    cfg = DepthEvalConfig(kind=kind, thresholds=_float_list(thresholds, "--thresholds"), resize=resize)
    cfg.validate()
    res = evaluate_depth_dirs(pred_dir, gt_dir, **dataclasses.asdict(cfg))
    if as_json:
        click.echo(strict_json.dumps({"config": dataclasses.asdict(cfg), **res}))
        return
    labels = list(res["overall"]["under"])
    header = ["view", "valid px", "missing", "abs-rel"] + [f"<{l}" for l in labels]
    header += ["inv abs-rel"] + [f"inv <{l}" for l in labels]

    def row(name, m):
        return (
            [name, str(m["num_valid"]), _pct(m["missing"]), _num(m["abs_rel"])]
            + [_pct(m["under"][l]) for l in labels]
            + [_num(m["inv_abs_rel"])]
            + [_pct(m["inv_under"][l]) for l in labels]
        )

    rows = [row(v, m) for v, m in res["views"].items()] + [row("overall", res["overall"])]
    _print_table(header, rows)
    if res["resized"]:
        click.echo(f"resized to the ground-truth size (nearest): {', '.join(res['resized'])}")
    for key, what in (("unmatched_pred", "predictions"), ("unmatched_gt", "ground-truth maps")):
        if res[key]:
            click.echo(f"{len(res[key])} {what} without a counterpart, not evaluated: {', '.join(res[key])}")


def _read_cloud(path: str):
    """``[N, 3]`` points of a PLY file (InputError / FormatError for a missing or bad file)."""
    from ibmvs.io.ply import read_point_cloud

    return read_point_cloud(path)["xyz"]


@command.command("cloud")
@click.option("--cloud", "cloud_path", required=True, help="Reconstructed point cloud (.ply).")
@click.option("--gt", "gt_path", required=True, help="Ground-truth point cloud (.ply), same frame and units.")
@click.option("--tol", default=",".join(f"{t:g}" for t in DEFAULT_TOLERANCES), show_default=True, help="Tolerances, comma-separated, in scene units.")
@click.option("--voxel", type=float, default=None, help="Voxel size of the per-voxel averaging [default: smallest tolerance; ETH3D: 0.01].")
@click.option("--max-dist", type=float, default=None, help="DTU-style cap: distances >= this are left out of the mean distances (DTU: 20 mm).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of a table.")
def cloud(cloud_path, gt_path, tol, voxel, max_dist, as_json):
    """ETH3D-style accuracy / completeness / F1 and DTU-style mean distances of a point cloud.

    No observed-space test (ETH3D has one): every reconstructed point counts for accuracy.
    """
    cfg = CloudEvalConfig(tolerances=_float_list(tol, "--tol"), voxel_size=voxel, max_dist=max_dist)
    cfg.validate()
    recon = _read_cloud(cloud_path)
    gt = _read_cloud(gt_path)
    res = evaluate_cloud(recon, gt, **dataclasses.asdict(cfg))
    if as_json:
        out = {"config": dataclasses.asdict(cfg), "cloud": cloud_path, "gt": gt_path, **res}
        click.echo(strict_json.dumps(out))
        return
    click.echo(f"reconstruction: {cloud_path} ({res['num_recon']} points)")
    click.echo(f"ground truth:   {gt_path} ({res['num_gt']} points)")
    click.echo(f"voxel size:     {res['voxel_size']:g}")
    rows = [
        [f"{r['tolerance']:g}", _pct(r["accuracy"]), _pct(r["completeness"]), _pct(r["f1"])]
        for r in res["per_tolerance"]
    ]
    _print_table(["tolerance", "accuracy", "completeness", "F1"], rows)
    cap = "" if res["max_dist"] is None else f" (distances >= {res['max_dist']:g} left out)"
    click.echo(f"mean distance{cap}:")
    click.echo(
        f"  accuracy (recon->GT) {_num(res['mean_accuracy_distance'], '.6g')}"
        f"  completeness (GT->recon) {_num(res['mean_completeness_distance'], '.6g')}"
        f"  overall {_num(res['overall_distance'], '.6g')}"
    )
    if res["max_dist"] is not None:
        click.echo(
            f"  left out: {_pct(res['accuracy_outlier_share'])} of recon, "
            f"{_pct(res['completeness_outlier_share'])} of GT points"
        )
