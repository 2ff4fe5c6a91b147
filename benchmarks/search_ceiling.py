"""How accurate IB-MVS could be with every decision right, on the scenes of ``accuracy.py``.

    python benchmarks/search_ceiling.py [--scenes 4] [--iterations 8,9] [--out FILE]

The T iterations of Sec. 3.2 are a binary search in inverse depth: ``H^0`` is the middle of the
range and ``H^{t+1} = H^t - ΔR^t (2 B^t - 1)`` with ``ΔR^t = R / 2^(t+1)``. Here ``B^t`` is the
oracle's hard decision (1 where the GT inverse depth lies beyond ``H^t`` in the direction of
``D_min = 1 / d_min``), so ``H^T`` is as close to the GT as T steps allow. The scenes, seeds,
sizes and depth ranges are those of ``benchmarks/accuracy.py`` (held-out synthetic scenes and the
Middlebury motorcycle), and so are the metrics (its ``Collector``: per view and pixel-pooled per data kind).
If this ceiling is far above the network's figures, the search's resolution is not what limits
them; the decisions are.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import click
import torch

from ibmvs import ops
from ibmvs.data.datasets import synthetic_sample
from ibmvs.geometry import inverse_depth_range

sys.path.insert(0, str(Path(__file__).resolve().parent))
from accuracy import AccuracyConfig, Collector, held_out_seeds  # noqa: E402  (the benchmark's seeds, sizes, metrics)


def oracle_depth(gt: torch.Tensor, depth_min: float, depth_max: float, iterations: int) -> torch.Tensor:
    """``1 / H^T`` of the update with every decision right, ``gt [H, W]`` (0 = invalid), float64."""
    d_min_inv, _, R = inverse_depth_range(torch.tensor(depth_min, dtype=torch.float64),
                                          torch.tensor(depth_max, dtype=torch.float64))
    gt_inv = torch.where(gt > 0, 1.0 / gt.clamp_min(1e-12), torch.zeros_like(gt))[None, None]
    H = torch.full_like(gt_inv, float(d_min_inv + R))  # H^0, the middle: (D_min + D_max) / 2
    for t in range(iterations):
        B = (gt_inv > H).to(gt.dtype)  # towards D_min (larger inverse depth) = "nearer"
        # the network's update (Eq. 2; one source, so Eq. 3's fusion is the identity), ΔR^t = R / 2^(t+1)
        H, _ = ops.hypothesis_update(H, B, None, (R / 2 ** (t + 1)).view(1), "mean", per_source=False,
                                     backend="torch")
    return 1.0 / H[0, 0]


@click.command()
@click.option("--scenes", default=4, show_default=True, help="Held-out synthetic scenes per kind.")
@click.option("--iterations", default="8,9", show_default=True, help="Comma-separated T values.")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None, help="Also write the JSON here.")
def main(scenes, iterations, out):
    cfg = AccuracyConfig(scenes=scenes)
    Ts = [int(x) for x in iterations.split(",")]
    samples = []
    if cfg.motorcycle:
        from ibmvs.data.middlebury import load_stereo_motorcycle  # noqa: PLC0415

        samples.append(("motorcycle", None, load_stereo_motorcycle()))
    for kind in cfg.kinds:
        for seed in held_out_seeds(kind, cfg.scenes, cfg.seed_base):
            samples.append((kind, seed, synthetic_sample(kind, seed, cfg.num_src, cfg.width, cfg.height)))
    per_view, col = [], Collector()
    for data, seed, s in samples:
        gt = s["ref_depth"].double()
        d_min, d_max = float(s["depth_min"]), float(s["depth_max"])
        row = {"data": data, "seed": seed, "size": list(gt.shape[::-1]), "depth_range": [d_min, d_max]}
        for T in Ts:
            row[f"T={T}"] = col.add(data, f"T={T}", oracle_depth(gt, d_min, d_max, T).numpy(), gt.numpy(), 0.0)
        per_view.append(row)
        print(data, seed, {k: v for k, v in row.items() if k.startswith("T=")}, file=sys.stderr)
    results = col.results()  # pixel-pooled per data kind, as accuracy.py's table
    for methods in results.values():
        for m in methods.values():
            del m["seconds_per_view"]  # nothing is timed here
    report = {"command": "python benchmarks/search_ceiling.py " + " ".join(sys.argv[1:]),
              "setting": f"accuracy.py's scenes ({cfg.width}x{cfg.height}, seeds from {cfg.seed_base}, "
                         f"{cfg.scenes} per kind, motorcycle 741x500), every decision right",
              "results": results, "per_view": per_view}
    text = json.dumps(report, indent=1)
    if out:
        out.write_text(text + "\n", encoding="utf-8")
    click.echo(text)


if __name__ == "__main__":
    main()
