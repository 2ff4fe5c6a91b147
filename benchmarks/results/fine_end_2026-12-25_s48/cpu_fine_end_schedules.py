"""Experiment: multi-scale passes incl. magnified late iterations. schedule like '0.5:2,1:3,2:3'."""
import sys, time, torch, numpy as np
import torch.nn.functional as F
sys.path.insert(0, "benchmarks")
from accuracy import synthetic_sample, to_gt_grid, held_out_seeds
from ibmvs.model import load_model, ViewCameras
from ibmvs.model.network import Features
from ibmvs.model.inference import pad_to_multiple
from ibmvs.geometry import scale_intrinsics
from ibmvs.data.middlebury import load_stereo_motorcycle
torch.set_num_threads(2)

def parse(text):
    return [(float(a), int(b)) for a, b in (p.split(":") for p in text.split(","))]

@torch.inference_mode()
def multiscale(model, s, sched, T=8):
    ref, src = s["ref_image"][None], s["src_images"][None]
    H0, W0 = ref.shape[-2:]
    m = model.cfg.stride * 2
    Hp, Wp = -(-H0 // m) * m, -(-W0 // m) * m
    ref, src = pad_to_multiple(ref, m, (Hp, Wp)), pad_to_multiple(src, m, (Hp, Wp))
    B, S = 1, src.shape[1]
    dmin, dmax = s["depth_min"].reshape(1), s["depth_max"].reshape(1)
    init, start = None, 0
    assert sum(n for _, n in sched) == T
    for scale, n in sched:
        r, sr = ref, src.flatten(0, 1)
        if scale < 1:
            f = int(round(1 / scale)); r, sr = F.avg_pool2d(r, f), F.avg_pool2d(sr, f)
        elif scale > 1:
            size = (int(Hp * scale), int(Wp * scale))
            r = F.interpolate(r, size=size, mode="bicubic", align_corners=False).clamp(0, 1)
            sr = F.interpolate(sr, size=size, mode="bicubic", align_corners=False).clamp(0, 1)
        h, w = r.shape[-2:]
        cams = ViewCameras(scale_intrinsics(s["ref_K"][None], w / Wp, h / Hp), scale_intrinsics(s["src_K"][None], w / Wp, h / Hp),
                           s["rel_R"][None], s["rel_t"][None])
        if init is not None:
            init = F.interpolate(init, size=(h, w), mode="bilinear", align_corners=False)
        feats = model.encode(torch.cat([r, sr], 0))
        rf, sf = Features([x[:B] for x in feats.levels]), Features([x[B:] for x in feats.levels])
        out = model.infer(rf, sf, cams, dmin, dmax, T, start=start, stop=start + n, init=init)
        init, start = out.inv_depth, start + n
    inv = init
    if inv.shape[-2:] != (Hp, Wp):
        import os
        if os.environ.get("BACK") == "pool":
            inv = F.avg_pool2d(inv, inv.shape[-1] // Wp)
        else:
            inv = F.interpolate(inv, size=(Hp, Wp), mode="bilinear", align_corners=False, antialias=True)
    return (1.0 / inv[0, 0, :H0, :W0]).numpy()

def score(d, gt):
    v = gt > 0; r = np.abs(d - gt)[v] / gt[v]
    return 100 * (r < .01).mean(), 100 * (r < .02).mean(), 100 * (r < .05).mean(), r.mean()

if __name__ == "__main__":
    weights, data, scheds = sys.argv[1], sys.argv[2], sys.argv[3:]
    model = load_model(weights, "cpu").eval()
    if data == "moto":
        samples = [("moto", {k: v for k, v in load_stereo_motorcycle().items() if k != "disparity"})]
    else:  # e.g. object:3 or room:3  (accuracy.py test scenes)
        kind, n = data.split(":")
        samples = [(f"{kind}{sd}", synthetic_sample(kind, sd, 4, 640, 480, torch.device("cpu")))
                   for sd in held_out_seeds(kind, int(n), 900000)]
    for sc in scheds:
        pooled = []
        for name, s in samples:
            t0 = time.time()
            gt = s["ref_depth"].numpy()
            d = multiscale(model, s, parse(sc))
            sc_ = score(d, gt); pooled.append((d, gt))
            print(f"{sc:22s} {name:10s} {sc_[0]:.1f}/{sc_[1]:.1f}/{sc_[2]:.1f} {sc_[3]:.4f}  {time.time()-t0:.0f}s", flush=True)
        if len(samples) > 1:
            r = np.concatenate([np.abs(d - g)[g > 0] / g[g > 0] for d, g in pooled])
            print(f"{sc:22s} POOLED     {100*(r<.01).mean():.1f}/{100*(r<.02).mean():.1f}/{100*(r<.05).mean():.1f} {r.mean():.4f}", flush=True)
