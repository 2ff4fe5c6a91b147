# Per-iteration decisions of the shipped weights on the motorcycle at x1 and x3 (no coarse start), CPU.
import sys, torch, numpy as np, torch.nn.functional as F
sys.path.insert(0, "benchmarks")
from accuracy import upscale_sample
from ibmvs.model import load_model, ViewCameras
from ibmvs.model.inference import estimate_depth
from ibmvs.eval.decisions import decision_trace
from ibmvs.data.middlebury import load_stereo_motorcycle
torch.set_num_threads(2)
s0 = {k: v for k, v in load_stereo_motorcycle().items() if k != "disparity"}
model = load_model(sys.argv[1], "cpu").eval()
for f in [float(a) for a in sys.argv[2].split(",")]:
    s = upscale_sample(s0, f) if f != 1 else s0
    H, W = s["ref_image"].shape[-2:]
    gt = F.interpolate(s0["ref_depth"][None, None], size=(H, W), mode="nearest")[0, 0]
    cams = ViewCameras(s["ref_K"][None], s["src_K"][None], s["rel_R"][None], s["rel_t"][None])
    with torch.no_grad():
        out = estimate_depth(model, s["ref_image"][None], s["src_images"][None], cams, s["depth_min"].reshape(1),
                             s["depth_max"].reshape(1), 8, return_history=True, coarse_start=())
    rows = decision_trace(out.history, gt, float(s["depth_min"]), float(s["depth_max"]), model.cfg.fusion)
    print(f"x{f}", " ".join("t%d %.1f/%.1f" % (r["t"], 100 * r["fused_correct"], 100 * r["in_reach"]) for r in rows), flush=True)
