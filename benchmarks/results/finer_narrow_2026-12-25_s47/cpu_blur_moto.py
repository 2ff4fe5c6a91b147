import sys, time, torch, numpy as np, torch.nn.functional as F
sys.path.insert(0, "benchmarks")
from accuracy import run_network
from ibmvs.model import load_model
from ibmvs.model.coarse_start import parse_coarse_start
from ibmvs.data.middlebury import load_stereo_motorcycle
torch.set_num_threads(2)
s = {k: v for k, v in load_stereo_motorcycle().items() if k != "disparity"}
gt = s["ref_depth"].numpy(); v = gt > 0
model = load_model(sys.argv[1], "cpu").eval()
def blur(x, sig):
    if sig == 0: return x
    r = int(3 * sig + 1); t = torch.arange(-r, r + 1, dtype=x.dtype); k = torch.exp(-t**2 / (2 * sig * sig)); k = k / k.sum()
    C = x.shape[1]
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1).expand(C, 1, 1, -1), groups=C)
    return F.conv2d(F.pad(x, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1).expand(C, 1, -1, 1), groups=C)
for sig in [float(a) for a in sys.argv[2].split(",")]:
    t = dict(s); t0 = time.time()
    t["ref_image"] = blur(s["ref_image"][None], sig)[0]; t["src_images"] = blur(s["src_images"], sig)
    d = run_network(model, t, (8,), torch.device("cpu"), parse_coarse_start("2:2"))[0][8]
    r = np.abs(d - gt)[v] / gt[v]
    print(f"sigma {sig}: %.1f/%.1f/%.1f %.4f  (%.0fs)" % (100 * (r < .01).mean(), 100 * (r < .02).mean(), 100 * (r < .05).mean(), r.mean(), time.time() - t0), flush=True)
