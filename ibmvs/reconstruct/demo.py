"""``ibmvs demo``: a synthetic scene, reconstructed with the shipped weights and scored against its GT."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ibmvs.data.synthetic import SynthConfig, generate_scene, write_colmap_scene
from ibmvs.eval.cloud import evaluate_cloud
from ibmvs.io.ply import read_point_cloud
from ibmvs.reconstruct.config import ReconstructConfig
from ibmvs.reconstruct.pipeline import reconstruct

#: Tolerances of the demo's scores, as fractions of the scene's median GT depth.
DEMO_TOLERANCES = (0.005, 0.01, 0.02)


@dataclass
class DemoConfig:
    out: Path = Path("ibmvs_demo")
    """Folder for the scene (``scene/``), the cloud and its workspace."""
    kind: str = "object"
    """Synthetic scene kind: ``object`` or ``room``."""
    views: int = 6
    """Number of views."""
    size: tuple[int, int] = (192, 144)
    """Image size (W, H)."""
    seed: int = 2026
    """Scene seed (not used in training)."""
    num_src: int = 3
    iters: int = 8
    device: str = "auto"
    weights: Path | None = None

    def validate(self) -> "DemoConfig":
        SynthConfig(kind=self.kind, num_views=self.views, width=self.size[0], height=self.size[1], seed=self.seed).validate()
        self.out = Path(self.out)
        return self


def run_demo(cfg: DemoConfig, log=print) -> dict:
    """Generate, reconstruct, evaluate; returns the reconstruct summary plus ``scores``."""
    cfg.validate()
    scene_dir = cfg.out / "scene"
    log(f"demo: rendering a synthetic '{cfg.kind}' scene ({cfg.views} views, {cfg.size[0]}x{cfg.size[1]}) -> {scene_dir}")
    scene = generate_scene(SynthConfig(kind=cfg.kind, num_views=cfg.views, width=cfg.size[0], height=cfg.size[1], seed=cfg.seed))
    write_colmap_scene(scene, scene_dir)
    rc = ReconstructConfig(images=scene_dir / "images", sparse=scene_dir / "sparse" / "0", out=cfg.out / "cloud.ply",
                           num_src=cfg.num_src, iters=cfg.iters, device=cfg.device, weights=cfg.weights,
                           max_size=max(cfg.size))
    summary = reconstruct(rc, log=log)
    recon = read_point_cloud(rc.out)["xyz"]
    gt = read_point_cloud(scene_dir / "gt" / "points.ply")["xyz"]
    depths = scene.depths[scene.depths > 0]
    median_depth = float(depths.median()) if depths.numel() else 1.0
    tols = [t * median_depth for t in DEMO_TOLERANCES]
    scores = evaluate_cloud(np.asarray(recon, np.float64), np.asarray(gt, np.float64), tols)
    log("demo: cloud vs ground truth (tolerance as a share of the median depth):")
    log("  tolerance   accuracy  completeness  F-score")
    for rel, row in zip(DEMO_TOLERANCES, scores["per_tolerance"]):
        log(f"  {100 * rel:7.1f} %   {100 * row['accuracy']:7.1f} %   {100 * row['completeness']:9.1f} %  {100 * row['f1']:6.1f} %")
    summary["scores"] = {"median_depth": median_depth, "relative_tolerances": list(DEMO_TOLERANCES), **scores}
    return summary
