"""Per validation scene (validate_weights' scenes: seeds 500-571 per kind, 640x480, ref view 0, sources 1-4,
range [0.95 min, 1.05 max]): the median epipolar span (px) of the search range over the ref's valid pixels
and the 4 sources, beside the shipped weights' share under 1 % (GPU, 2:2; stage3_lr_2026-12-25_s45 records)."""
import json, sys, torch, numpy as np
from ibmvs.data.synthetic import SynthConfig, generate_scene
from ibmvs.geometry import pixel_centers, backproject, project, transform, relative_pose
torch.set_num_threads(2)
REC = "benchmarks/results/stage3_lr_2026-12-25_s45/"
acc = {}
for f, first in (("call3_val32_mA.jsonl", 500), ("call3_val40_mA.jsonl", 532)):
    r = json.loads([l for l in open(REC + f) if l.startswith("{")][0])
    for kind in ("object", "room"):
        for i, a in enumerate(r[kind]["under_1_per_scene"]):
            acc[(kind, first + i)] = a
for kind in ("object", "room"):
    for seed in range(500, 572):
        sc = generate_scene(SynthConfig(kind=kind, num_views=5, width=640, height=480, seed=seed, sparse_points_per_view=0))
        d = sc.depths[0]; H, W = d.shape; v = d > 0
        uv = pixel_centers(H, W).reshape(1, -1, 2)[:, v.reshape(-1)]
        Kinv = torch.linalg.inv(sc.K[0])[None]
        R, t = relative_pose(sc.R[0].double(), sc.t[0].double(), sc.R[1:].double(), sc.t[1:].double())
        lo, hi = (float(x) for x in sc.depth_ranges[0])
        ps = []
        for z in (lo, hi):
            X = backproject(uv, torch.full(uv.shape[:2], z), Kinv).expand(4, -1, -1)
            p, _ = project(transform(X, R.float(), t.float()), sc.K[1:])
            ps.append(p)
        span = (ps[1] - ps[0]).norm(dim=-1)  # [4, n]
        print(json.dumps({"kind": kind, "seed": seed, "span_median": round(float(span.median()), 1),
                          "span_p10": round(float(span.quantile(0.1)), 1) if span.numel() < 2**24 else None,
                          "under_1": acc.get((kind, seed))}), flush=True)
