"""Epipolar span (px) of the search range d_min..d_max per valid pixel: motorcycle vs synthetic S=1 pairs,
and the training pairs (sample_training_batch draws)."""
import sys, torch, numpy as np
from ibmvs.data.datasets import synthetic_sample
from ibmvs.geometry import pixel_centers, backproject, project, transform
from ibmvs.data.middlebury import load_stereo_motorcycle
torch.set_num_threads(2)
def span(s):
    d = s["ref_depth"]; H, Wd = d.shape
    uv = pixel_centers(H, Wd).reshape(1, -1, 2)
    Kinv = torch.linalg.inv(s["ref_K"])[None]
    out = []
    for z in (float(s["depth_min"]), float(s["depth_max"])):
        X = backproject(uv, torch.full((1, H * Wd), z), Kinv)
        p, _ = project(transform(X, s["rel_R"][:1], s["rel_t"][:1]), s["src_K"][:1])
        out.append(p)
    sp = (out[1] - out[0]).norm(dim=-1).reshape(H, Wd).numpy()
    return sp[d.numpy() > 0]
def q(x): return "median %.1f  p10 %.1f p90 %.1f" % tuple(np.percentile(x, [50, 10, 90]))
if __name__ == "__main__":
    s = {k: v for k, v in load_stereo_motorcycle().items() if k != "disparity"}
    print("moto", q(span(s)), "range", float(s["depth_min"]), float(s["depth_max"]))
    for kind in ("object", "room"):
        allv = []
        for seed in range(500, 506):
            x = span(synthetic_sample(kind, seed, 1, 640, 480, "cpu")); allv.append(x)
            print(kind, seed, q(x), flush=True)
        print(kind, "pooled", q(np.concatenate(allv)))
