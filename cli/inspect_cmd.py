"""``ibmvs inspect``: read a sparse model, validate it, and show cameras, views, depth ranges and sources.

Exit code 0 when no error was found, 2 otherwise (after every problem is printed, one per line on
stderr). An unreadable model is a one-line ``error:`` (see ``main.py``).
"""
from __future__ import annotations

import json
import math
import sys

import click

from ibmvs.errors import IbmvsError
from ibmvs.io.colmap import CAMERA_MODELS
from ibmvs.scene import Problem, Scene
from ibmvs.view_selection import ViewSelectionConfig, parse_depth_range, plan_views


def _depth_range_option(ctx, param, value):
    if value is None:
        return None
    try:
        return parse_depth_range(value)
    except IbmvsError as exc:
        raise click.BadParameter(str(exc).removeprefix("--depth-range: ")) from None


def _num(x: float):
    """JSON-safe float: non-finite values become ``None``."""
    x = float(x)
    return x if math.isfinite(x) else None


def build_report(scene: Scene, config: ViewSelectionConfig, depth_range=None) -> dict:
    """The content of ``inspect`` as a JSON-serialisable dict (problems include view-selection ones)."""
    problems = list(scene.problems)
    plan = None
    try:
        plan = plan_views(scene, config, depth_range=depth_range, strict=False)
    except IbmvsError as exc:
        problems.append(Problem("error", f"view selection failed: {exc}"))
    if plan is not None:
        problems += [Problem("warning", w) for w in plan.depth.warnings]
        problems += [Problem("error", e) for e in plan.depth.errors]

    view_of_camera = {}
    for v in scene.views:
        view_of_camera.setdefault(v.camera.id, v)
    cameras = []
    for cam in scene.model.cameras.values():
        names = CAMERA_MODELS.get(cam.model, (None, ()))[1]
        view = view_of_camera.get(cam.id)
        cameras.append(
            {
                "id": int(cam.id),
                "model": cam.model,
                "width": int(cam.width),
                "height": int(cam.height),
                "params": {n: _num(p) for n, p in zip(names, list(cam.params))},
                "needs_undistortion": bool(view.needs_undistortion) if view is not None else None,
            }
        )
    images = []
    for i, v in enumerate(scene.views):
        entry = {
            "id": int(v.image_id),
            "name": v.name,
            "camera_id": int(v.camera.id),
            "num_points2D": int(v.num_points2D),
            "num_observations": int(v.num_observations),
            "num_points3D": int(len(v.point_indices)),
            "depth_range": None,
            "depth_range_origin": None,
            "sources": [],
        }
        if plan is not None:
            lo, hi = plan.depth.ranges[i]
            entry["depth_range"] = [_num(lo), _num(hi)] if math.isfinite(lo) and math.isfinite(hi) else None
            entry["depth_range_origin"] = plan.depth.origins[i]
            entry["sources"] = [
                {"id": int(scene.views[j].image_id), "name": scene.views[j].name, "score": _num(plan.scores[i, j])}
                for j in plan.sources[i]
            ]
        images.append(entry)
    return {
        "sparse_dir": str(scene.sparse_dir) if scene.sparse_dir else None,
        "image_dir": str(scene.image_dir) if scene.image_dir else None,
        "cameras": cameras,
        "images": images,
        "num_points": int(scene.points.shape[0]),
        "problems": [p.as_dict() for p in problems],
        "num_errors": sum(p.severity == "error" for p in problems),
        "num_warnings": sum(p.severity == "warning" for p in problems),
    }


def _fmt(x) -> str:
    return "nan" if x is None else f"{x:.6g}"


def format_report(report: dict) -> str:
    """Human-readable text of :func:`build_report`'s dict."""
    lines = [f"sparse model: {report['sparse_dir']}", f"image folder: {report['image_dir'] or '(none)'}", ""]
    lines.append(f"cameras ({len(report['cameras'])}):")
    for c in report["cameras"]:
        params = " ".join(f"{n}={_fmt(v)}" for n, v in c["params"].items())
        flag = "  [distorted: needs undistortion]" if c["needs_undistortion"] else ""
        lines.append(f"  {c['id']}: {c['model']} {c['width']}x{c['height']} {params}{flag}")
    lines.append("")
    lines.append(f"registered images ({len(report['images'])}):")
    for im in report["images"]:
        lines.append(
            f"  {im['id']}: {im['name']}  camera {im['camera_id']}  "
            f"{im['num_observations']} observations of {im['num_points3D']} points ({im['num_points2D']} 2D points)"
        )
    lines.append("")
    lines.append(f"points: {report['num_points']}")
    lines.append("")
    lines.append("views (depth range, source views with scores):")
    for im in report["images"]:
        dr = im["depth_range"]
        rng = f"[{_fmt(dr[0])}, {_fmt(dr[1])}] ({im['depth_range_origin']})" if dr else "[none]"
        srcs = ", ".join(f"{s['name']} ({_fmt(s['score'])})" for s in im["sources"]) or "(none)"
        lines.append(f"  {im['name']}: depth {rng}; sources: {srcs}")
    lines.append("")
    lines.append(f"problems: {report['num_errors']} errors, {report['num_warnings']} warnings")
    return "\n".join(lines)


@click.command("inspect")
@click.argument("sparse_dir", type=click.Path(file_okay=False, path_type=str))
@click.option("--images", "image_dir", type=click.Path(file_okay=False, path_type=str), default=None,
              help="Image folder (default: images/ beside SPARSE_DIR or its parent).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of text.")
@click.option("--num-src", type=click.IntRange(min=1), default=ViewSelectionConfig.num_src, show_default=True,
              help="Source views per reference view.")
@click.option("--depth-range", callback=_depth_range_option, default=None, metavar="MIN,MAX",
              help="Use this depth range for every view instead of the sparse points'.")
def command(sparse_dir, image_dir, as_json, num_src, depth_range):
    """Validate a COLMAP sparse model and show cameras, images, depth ranges and source views."""
    config = ViewSelectionConfig(num_src=num_src).validate()
    scene = Scene.load(sparse_dir, image_dir=image_dir, strict=False)
    report = build_report(scene, config, depth_range)
    if as_json:
        click.echo(json.dumps(report, indent=2, allow_nan=False))
    else:
        click.echo(format_report(report))
    for p in report["problems"]:
        click.echo(str(Problem(**p)), err=True)
    if report["num_errors"]:
        sys.exit(2)
