"""``ibmvs reconstruct``: a COLMAP sparse model and its images -> a fused point cloud."""
from __future__ import annotations

from pathlib import Path

import click

from ibmvs.fusion import PAPER_PRESETS
from ibmvs.model.coarse_start import parse_coarse_start, parse_fine_end
from ibmvs.reconstruct import DEFAULT_MAX_SIZE, ReconstructConfig, reconstruct
from ibmvs.view_selection import parse_depth_range


@click.command("reconstruct")
@click.option("--images", required=True, type=click.Path(path_type=Path), help="Folder of the input images.")
@click.option("--sparse", required=True, type=click.Path(path_type=Path), help="COLMAP sparse model (sparse/ or sparse/0).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Point cloud to write (binary PLY).")
@click.option("--workspace", type=click.Path(path_type=Path), default=None,
              help="Dense workspace (COLMAP layout). Default: <out>_workspace beside the cloud.")
@click.option("--max-size", type=int, default=None,
              help=f"Longest side of the depth maps. Default: {DEFAULT_MAX_SIZE['cuda']} on a GPU, "
                   f"{DEFAULT_MAX_SIZE['cpu']} on the CPU (lowered automatically if memory is short).")
@click.option("--num-src", type=int, default=4, show_default=True, help="Source views per reference view.")
@click.option("--iters", type=int, default=9, show_default=True, help="IB-MVS iterations T.")
@click.option("--coarse-start", default="auto", show_default=True, metavar="auto|none|FACTOR:N[,...]",
              help="Run the first N iterations on images downscaled FACTOR times (e.g. 2:3; ours, not the paper's); "
                   "auto: by the depth-map size; none: the paper's algorithm.")
@click.option("--fine-end", default="auto", show_default=True, metavar="auto|none|FACTOR:N",
              help="Run the last N iterations on images magnified FACTOR times (e.g. 2:3; ours, not the paper's); "
                   "auto: 2:3 where the coarse start is 2:2 (longest side 640-1024), else none; none: all at full size.")
@click.option("--depth-range", type=str, default=None, help="MIN,MAX depth for every view (default: from the sparse points).")
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda or cuda:N.")
@click.option("--dtype", type=click.Choice(["auto", "float32", "bfloat16"]), default="auto", show_default=True,
              help="Network precision (bfloat16 = autocast; auto = bfloat16 on CUDA, float32 on the CPU).")
@click.option("--compile/--no-compile", "compile_nets", default=None,
              help="torch.compile the networks at the first view (1984x1312 on an H200: about 80 s with an empty compile "
                   "cache, 17 s with a warm one) [default: on CUDA].")
@click.option("--weights", type=click.Path(path_type=Path), default=None, help="Checkpoint (default: shipped weights).")
@click.option("--backend", type=click.Choice(["auto", "torch", "ext"]), default="auto", show_default=True,
              help="Compiled ops (ext) or the pure-PyTorch path.")
@click.option("--preset", type=click.Choice(["default", *PAPER_PRESETS]), default="default", show_default=True,
              help="Fusion preset: the paper's S_g and g per benchmark type.")
@click.option("--min-views", "min_views", type=int, default=None, help="S_g: agreeing source views needed (overrides the preset).")
@click.option("--reproj-error", type=float, default=None, help="g: reprojection threshold in pixels (overrides the preset).")
@click.option("--depth-error", type=float, default=None, help="Relative depth threshold (default 0.01).")
@click.option("--min-confidence", type=float, default=None, help="Drop pixels with a lower confidence (0..1) before fusion.")
@click.option("--resume", is_flag=True, help="Reuse finished per-view results from the workspace.")
@click.option("--no-previews", is_flag=True, help="Skip the PNG previews.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON on stdout.")
def command(images, sparse, out, workspace, max_size, num_src, iters, coarse_start, fine_end, depth_range, device, dtype, compile_nets, weights,
            backend, preset, min_views, reproj_error, depth_error, min_confidence, resume, no_previews, as_json):
    """Estimate a depth map per view with IB-MVS and fuse them into a point cloud."""
    cfg = ReconstructConfig(
        images=images, sparse=sparse, out=out, workspace=workspace, max_size=max_size, num_src=num_src, iters=iters,
        coarse_start=parse_coarse_start(coarse_start), fine_end=parse_fine_end(fine_end),
        depth_range=parse_depth_range(depth_range) if depth_range else None, device=device, dtype=dtype,
        compile=compile_nets, weights=weights, backend=backend, preset=preset, min_consistent_views=min_views, reproj_error=reproj_error,
        rel_depth_error=depth_error, min_confidence=min_confidence, resume=resume, previews=not no_previews,
    )
    summary = reconstruct(cfg)
    if as_json and "rank" not in summary:  # under torchrun: rank 0 only (the others return their share)
        import json

        click.echo(json.dumps(summary, default=str))
