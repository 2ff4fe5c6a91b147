import sys, torch, numpy as np, torch.nn.functional as F
sys.path.insert(0, "benchmarks")  # run from the repository root
from accuracy import run_network
from ibmvs.model import load_model
from ibmvs.model.coarse_start import parse_coarse_start
from ibmvs.geometry import scale_intrinsics
from ibmvs.data.middlebury import load_stereo_motorcycle
torch.set_num_threads(2)
s = {k: v for k, v in load_stereo_motorcycle().items() if k != "disparity"}
gt = s["ref_depth"].numpy(); v = gt > 0; H, W = gt.shape
model = load_model(sys.argv[1], "cpu").eval()
for f in [float(x) for x in sys.argv[2].split(",")]:
    t = dict(s)
    h, w = int(round(H * f)), int(round(W * f))
    t["ref_image"] = F.interpolate(s["ref_image"][None], size=(h, w), mode="bicubic", align_corners=False, antialias=True)[0].clamp(0, 1)
    t["src_images"] = F.interpolate(s["src_images"], size=(h, w), mode="bicubic", align_corners=False, antialias=True).clamp(0, 1)
    t["ref_K"] = scale_intrinsics(s["ref_K"], w / W, h / H); t["src_K"] = scale_intrinsics(s["src_K"], w / W, h / H)
    t["ref_depth"] = torch.zeros(h, w)
    for cs in sys.argv[3].split(","):
        d = run_network(model, t, (8,), torch.device("cpu"), parse_coarse_start(cs))[0][8]
        # back to the GT grid: inverse depth, area-averaged
        inv = torch.tensor(1.0 / d)[None, None]
        inv = F.interpolate(inv, size=(H, W), mode="bilinear", align_corners=False, antialias=True)[0, 0].numpy()
        dd = 1.0 / inv
        r = np.abs(dd - gt)[v] / gt[v]
        print(f"scale {f} {w}x{h} {cs}: %.1f/%.1f/%.1f %.4f" % (100 * (r < .01).mean(), 100 * (r < .02).mean(), 100 * (r < .05).mean(), r.mean()), flush=True)
