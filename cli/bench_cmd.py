"""``ibmvs bench``: per-view time, peak memory, stage breakdown, fusion time and depth accuracy.

Renders a synthetic scene at ``--resolution`` and runs the depth estimation on it; what is
measured and how is documented in :mod:`ibmvs.bench`. Prints a table, or exactly one JSON object
on stdout with ``--json`` (progress and notices go to stderr; NaN is written as ``null``).
"""
from __future__ import annotations

import click

from ibmvs.bench import BenchConfig, format_report, parse_resolution, run_bench
from ibmvs.model.coarse_start import parse_coarse_start, parse_fine_end
from ibmvs.io import strict_json


@click.command(name="bench")
@click.option("--resolution", default="1984x1312", show_default=True, help="WIDTHxHEIGHT of the synthetic images.")
@click.option("--sources", type=int, default=4, show_default=True, help="Source views S per reference view.")
@click.option("--iters", type=int, default=9, show_default=True, help="Iterations T of the depth inference.")
@click.option("--coarse-start", default="auto", show_default=True, metavar="auto|none|FACTOR:N[,...]",
              help="The first N iterations on images downscaled FACTOR times, as reconstruct --coarse-start "
                   "(none: the paper's algorithm).")
@click.option("--fine-end", default="auto", show_default=True, metavar="auto|none|FACTOR:N",
              help="The last N iterations on images magnified FACTOR times, as reconstruct --fine-end (auto: 2:3 where the coarse start is 2:2; none: all at full size).")
@click.option("--dtype", type=click.Choice(["auto", "float32", "bfloat16"]), default="auto", show_default=True,
              help="Compute precision (bfloat16 = autocast; auto = bfloat16 on CUDA, float32 on the CPU).")
@click.option("--backend", type=click.Choice(["auto", "torch", "ext"]), default="auto", show_default=True,
              help="Op backend; the one that really ran is reported.")
@click.option("--device", default="auto", show_default=True, help="auto, cpu, cuda or cuda:N.")
@click.option("--warmup", type=int, default=2, show_default=True, help="Untimed views first.")
@click.option("--repeats", type=int, default=5, show_default=True, help="Timed views (median reported).")
@click.option("--views", type=int, default=10, show_default=True, help="Views in the synthetic scene.")
@click.option("--scene", "scene_kind", type=click.Choice(["room", "object"]), default="room", show_default=True,
              help="Synthetic scene kind.")
@click.option("--seed", type=int, default=0, show_default=True, help="Scene seed.")
@click.option("--weights", default=None, help="Checkpoint (default: the shipped weights).")
@click.option("--cudnn-benchmark/--no-cudnn-benchmark", default=True, show_default=True,
              help="torch.backends.cudnn.benchmark (autotuned convolutions).")
@click.option("--channels-last/--no-channels-last", default=None,
              help="Channels-last (NHWC) weights and inputs [default: on, as reconstruct].")
@click.option("--source-chunk", type=click.IntRange(min=0), default=None,
              help="Sources per D-Net/W-Net batch, 0 = all [default: by image size, as reconstruct].")
@click.option("--cuda-graphs/--no-cuda-graphs", default=False, show_default=True,
              help="Replay each view from a CUDA graph (captured at the 2nd view; CUDA only).")
@click.option("--compile/--no-compile", "compile_nets", default=None,
              help="torch.compile the networks, compiled during the warm-up views [default: on CUDA].")
@click.option("--profile/--no-profile", default=True, show_default=True, help="Per-stage breakdown (one extra view).")
@click.option("--kernels", "top_kernels", type=click.IntRange(min=0), default=0, show_default=True,
              help="With --profile: list this many kernels with the most device time (CPU: operators by CPU time).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of the table.")
def command(resolution, sources, iters, coarse_start, fine_end, dtype, backend, device, warmup, repeats, views, scene_kind, seed, weights,
            cudnn_benchmark, channels_last, source_chunk, cuda_graphs, compile_nets, profile, top_kernels, as_json):
    """Benchmark the depth estimation on a synthetic scene."""
    cfg = BenchConfig(
        resolution=parse_resolution(resolution), sources=sources, iters=iters,
        coarse_start=parse_coarse_start(coarse_start), fine_end=parse_fine_end(fine_end), dtype=dtype, backend=backend,
        device=device, warmup=warmup, repeats=repeats, views=views, seed=seed, weights=weights,
        scene_kind=scene_kind, cudnn_benchmark=cudnn_benchmark, channels_last=channels_last, source_chunk=source_chunk,
        cuda_graphs=cuda_graphs, compile=compile_nets, profile=profile, top_kernels=top_kernels,
    ).validate()
    report = run_bench(cfg, log=lambda msg: click.echo(msg, err=True))
    if as_json:
        click.echo(strict_json.dumps(report))
    else:
        click.echo(format_report(report))
