"""One magnified run of the network (and of the plane sweep) per scene, its depth brought back to the GT grid both
ways (area-averaged inverse depth; the sample centred on each GT pixel); under 1 / 2 / 5 %, T = 8, 2:2."""
import sys, time, torch, numpy as np
sys.path.insert(0, "benchmarks")  # run from the repository root
from accuracy import run_network, upscale_sample, to_gt_grid
from ibmvs.model import load_model
from ibmvs.model.coarse_start import parse_coarse_start
from ibmvs.data.middlebury import load_stereo_motorcycle
from ibmvs.data.datasets import synthetic_sample
torch.set_num_threads(2)
k = int(sys.argv[1])
CS = __import__("os").environ.get("COARSE_START", "2:2")
model = load_model("ibmvs/weights/ibmvs_default.pt", "cpu").eval()
jobs = [("motorcycle", None)] + [(a.split(":")[0], int(a.split(":")[1])) for a in sys.argv[2:] if a != "--no-motorcycle"]
if "--no-motorcycle" in sys.argv:
    jobs = jobs[1:]
for data, seed in jobs:
    s = ({k_: v for k_, v in load_stereo_motorcycle().items() if k_ != "disparity"} if data == "motorcycle"
         else synthetic_sample(data, seed, 4, 640, 480, "cpu"))
    gt = s["ref_depth"].numpy(); v = gt > 0
    t0 = time.time()
    d = run_network(model, upscale_sample(s, float(k)), (8,), torch.device("cpu"), parse_coarse_start(CS))[0][8]
    out = []
    for mode in ("area", "nearest") if k % 2 else ("area",):
        r = np.abs(to_gt_grid(d, *gt.shape, mode) - gt)[v] / gt[v]
        out.append("%s %.1f/%.1f/%.1f %.4f" % (mode, 100 * (r < .01).mean(), 100 * (r < .02).mean(), 100 * (r < .05).mean(), r.mean()))
    print(data, seed, f"x{k}", CS, " | ".join(out), "(%.0f s)" % (time.time() - t0), flush=True)
