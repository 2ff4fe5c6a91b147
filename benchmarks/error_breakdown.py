"""Where the network misses: the share under 1 % split by visibility and by texture.

    python benchmarks/error_breakdown.py [--weights CKPT] [--scenes 4] [--size 640x480] [--plane-sweep]
                                         [--oracle-fusion] [--coarse-start 2:2] [--out FILE]

The scenes, seeds, S and T of ``accuracy.py`` (held-out synthetic scenes, S = 4, T = 8). Every
valid reference pixel gets two labels from the exact ground truth:

* **visible in k sources** (k = 0..S): its GT point projects inside source s, in front of it,
  and source s's GT depth there agrees with the point's depth within 1 % (at any of the 4 source
  pixels around the projection, so that slanted surfaces are not miscounted): not occluded, not
  outside the image;
* **texture**: the standard deviation of the reference image's grey level (0..1) in a 7x7
  window, binned at fixed edges (:data:`TEXTURE_EDGES`).

Methods: the network; with ``--plane-sweep`` also accuracy.py's plane-sweep baseline (same planes
and window); with ``--oracle-fusion`` also the network with Eq. 3's fusion weights set from the GT
visibility (equal over the sources that see the pixel, zero for the others) instead of the
W-Net's, which asks how much a visibility-perfect W-Net could add. ``--coarse-start`` runs the network
with accuracy.py's option of that name (default: the paper's algorithm). For each label and method the
report gives the share of the kind's valid pixels it holds and the share of those under 1 % / 5 %
relative depth error. If most misses sit in one class (e.g. pixels seen by
no source, which no matching can recover), that says where training should go — or which part
of the aim is out of reach.
"""
from __future__ import annotations

import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import click
import torch
import torch.nn.functional as F

from ibmvs.data.synthetic import sample_training_batch
from ibmvs.errors import InputError
from ibmvs.geometry import VISIBILITY_TOLERANCE, source_visibility
from ibmvs.io import atomic_write_text, strict_json
from ibmvs.model import DEFAULT_WEIGHTS, IBMVS, LevelOutput, load_model
from ibmvs.model.coarse_start import parse_coarse_start

sys.path.insert(0, str(Path(__file__).resolve().parent))
from accuracy import AccuracyConfig, _pct, held_out_seeds, run_network, run_plane_sweep  # noqa: E402  (its scenes, runs, format)

#: Bin edges of the 7x7 grey-level standard deviation (images in 0..1).
TEXTURE_EDGES = (0.0, 0.01, 0.02, 0.04, 0.08, float("inf"))
#: ``w_s`` of a source that does not see the pixel in the GT-visibility fusion (``exp(-30)`` ~ 1e-13).
ORACLE_HIDDEN_LOGIT = 30.0
@contextmanager
def fusion_logits_replaced(model: IBMVS, logits: Callable[[LevelOutput], torch.Tensor]):
    """Within the block, the full-resolution level of ``model.decide`` carries ``logits(full)``
    (``[B, S, H, W]``, H and W as padded by :func:`~ibmvs.model.estimate_depth`) instead of the
    W-Net's ``w_s``, so Eq. 3 of the unchanged loop (:meth:`IBMVS.iterate`, run eagerly) fuses
    with ``W_s = exp(-logits)``. Needs W-Net fusion (with ``mean`` the weights are ignored)."""
    if model.cfg.fusion != "wnet":
        raise InputError(f"fusion weights can only be replaced with W-Net fusion, not {model.cfg.fusion!r}")
    decide = model.decide

    def replaced(ctx, inv_depth, weights=True):
        levels = decide(ctx, inv_depth, weights)
        levels[-1] = LevelOutput(levels[-1].masks, logits(levels[-1]))
        return levels

    graphs, model.cuda_graphs = model.cuda_graphs, False  # a replayed CUDA graph would not call decide
    model.decide = replaced  # an instance attribute shadows the method until deleted
    try:
        yield model
    finally:
        del model.decide
        model.cuda_graphs = graphs


def local_texture(image: torch.Tensor, window: int = 7) -> torch.Tensor:
    """``[H, W]`` standard deviation of the grey level of ``image [3, H, W]`` in a ``window`` box
    (replicate padding)."""
    grey = image.mean(0, keepdim=True)[None]
    padded = F.pad(grey, [window // 2] * 4, mode="replicate")
    mean = F.avg_pool2d(padded, window, stride=1)
    mean_sq = F.avg_pool2d(padded * padded, window, stride=1)
    return (mean_sq - mean * mean).clamp_min(0).sqrt()[0, 0]


def class_shares(labels: torch.Tensor, rel_err: torch.Tensor, valid: torch.Tensor, classes) -> list[dict]:
    """Per class ``c`` of ``labels`` (same shape as ``rel_err``, over ``valid`` pixels): its pixel
    count and the counts under 1 % and 5 % (raw counts, so that scenes pool by summing)."""
    out = []
    for c in classes:
        m = valid & (labels == c)
        out.append({"class": c, "pixels": int(m.sum()), "under_1": int((m & (rel_err < 0.01)).sum()),
                    "under_5": int((m & (rel_err < 0.05)).sum())})
    return out


def _pool(rows: list[list[dict]]) -> list[dict]:
    pooled = []
    for parts in zip(*rows):
        n = sum(p["pixels"] for p in parts)
        u1, u5 = sum(p["under_1"] for p in parts), sum(p["under_5"] for p in parts)
        pooled.append({"class": parts[0]["class"], "pixels": n, "under_1": u1, "under_5": u5})
    total = sum(p["pixels"] for p in pooled)
    for p in pooled:
        p["share_of_pixels"] = p["pixels"] / total if total else None
        p["share_under_1"] = p["under_1"] / p["pixels"] if p["pixels"] else None
        p["share_under_5"] = p["under_5"] / p["pixels"] if p["pixels"] else None
    return pooled


def render_scene(kind: str, seed: int, cfg: AccuracyConfig) -> dict:
    """accuracy.py's scene ``seed`` (:func:`~ibmvs.data.datasets.synthetic_sample`, the same
    generator) with the sources' GT depths ``src_depths [S, H, W]`` kept, float32 on the CPU."""
    return sample_training_batch(kind, cfg.num_src, cfg.width, cfg.height, torch.Generator().manual_seed(int(seed)))


def breakdown(model, kind: str, seeds: list[int], cfg: AccuracyConfig, iterations: int, device: torch.device,
              plane_sweep: bool = False, oracle_fusion: bool = False, log=print) -> dict:
    """Pooled visibility and texture classes of each method's depth on ``seeds`` of ``kind``:
    ``{method: {"visibility": [...], "texture": [...]}, "seeds": seeds}``."""
    tex_edges = torch.tensor(TEXTURE_EDGES)
    rows: dict[str, dict[str, list]] = {}
    for seed in seeds:
        t0 = time.perf_counter()
        s = render_scene(kind, seed, cfg)
        gt = s["ref_depth"]
        valid = gt > 0
        seen = source_visibility(*(x[None] for x in (gt, s["src_depths"], s["ref_K"], s["src_K"], s["rel_R"], s["rel_t"])))[0]
        vis = seen.sum(0)
        tex = torch.bucketize(local_texture(s["ref_image"]), tex_edges[1:-1], right=True)
        inputs = {k: v.to(device) for k, v in s.items() if k != "src_depths"}
        preds = {f"ibmvs T={iterations}": run_network(model, inputs, (iterations,), device, cfg.coarse_start)[0][iterations]}
        if plane_sweep:
            preds["plane sweep"] = run_plane_sweep(inputs, cfg, device)[0]
        if oracle_fusion:
            hidden = torch.where(seen, 0.0, ORACLE_HIDDEN_LOGIT).to(device)[None]  # all hidden: equal weights
            with fusion_logits_replaced(model, lambda full: hidden.to(full.masks.dtype)):
                preds[f"ibmvs T={iterations}, GT-visibility fusion"] = run_network(model, inputs, (iterations,), device,
                                                                                 cfg.coarse_start)[0][iterations]
        line = []
        for method, pred in preds.items():
            rel = (torch.as_tensor(pred) - gt).abs() / gt.clamp_min(1e-12)
            rel = torch.where(valid & rel.isfinite(), rel, torch.full_like(gt, float("inf")))
            r = rows.setdefault(method, {"visibility": [], "texture": []})
            r["visibility"].append(class_shares(vis, rel, valid, range(cfg.num_src + 1)))
            r["texture"].append(class_shares(tex, rel, valid, range(len(TEXTURE_EDGES) - 1)))
            line.append(f"{method} under 1 % {float((rel[valid] < 0.01).float().mean()):.3f}")
        log(f"{kind} seed {seed}: {', '.join(line)}, seen by no source {float((vis[valid] == 0).float().mean()):.3f} "
            f"({time.perf_counter() - t0:.0f} s)")
    out = {method: {label: _pool(r[label]) for label in r} for method, r in rows.items()}
    out["seeds"] = seeds
    return out


@click.command()
@click.option("--weights", type=click.Path(exists=True, dir_okay=False), default=None, help="Checkpoint (default: shipped).")
@click.option("--scenes", default=4, show_default=True, help="Held-out scenes per kind (accuracy.py's seeds).")
@click.option("--size", default="640x480", show_default=True, help="WxH (multiples of 16).")
@click.option("--iterations", default=8, show_default=True, help="T.")
@click.option("--device", default="cpu", show_default=True)
@click.option("--plane-sweep", is_flag=True, help="Also break down accuracy.py's plane-sweep baseline.")
@click.option("--oracle-fusion", is_flag=True,
              help="Also run the network with Eq. 3's weights from the GT visibility instead of the W-Net.")
@click.option("--coarse-start", default="none", show_default=True,
              help="The network's first iterations at a smaller size, as accuracy.py's option (none = the paper's algorithm).")
@click.option("--out", type=click.Path(dir_okay=False, path_type=Path), default=None, help="Also write the JSON here.")
def main(weights, scenes, size, iterations, device, plane_sweep, oracle_fusion, coarse_start, out):
    try:
        width, height = (int(x) for x in size.lower().split("x"))
    except ValueError:
        raise click.UsageError(f"--size: expected WxH, got {size!r}") from None
    cfg = AccuracyConfig(weights=weights, scenes=scenes, width=width, height=height, iterations=(iterations,))
    try:
        cfg.coarse_start = parse_coarse_start(coarse_start)
        cfg.validate()
    except InputError as e:
        raise click.UsageError(str(e)) from None
    dev = torch.device(device)
    model = load_model(weights or DEFAULT_WEIGHTS, dev)
    report = {"command": " ".join(sys.argv), "weights": str(weights or DEFAULT_WEIGHTS), "size": [width, height],
              "num_src": cfg.num_src, "iterations": iterations, "coarse_start": coarse_start, "texture_edges": list(TEXTURE_EDGES[:-1]),
              "visibility_tolerance": VISIBILITY_TOLERANCE, "kinds": {}}
    for kind in cfg.kinds:
        seeds = held_out_seeds(kind, scenes, cfg.seed_base)
        report["kinds"][kind] = breakdown(model, kind, seeds, cfg, iterations, dev, plane_sweep, oracle_fusion)
    for kind, r in report["kinds"].items():
        for method in (m for m in r if m != "seeds"):
            for label in ("visibility", "texture"):
                print(f"{kind}, {method}, {label}: " + ", ".join(
                    f"{p['class']}: {_pct(p['share_of_pixels'])} % of px, {_pct(p['share_under_1'])} % < 1 %"
                    for p in r[method][label]))
    text = strict_json.dumps(report, indent=1)  # NaN -> null
    if out:
        atomic_write_text(out, text + "\n")


if __name__ == "__main__":
    main()
