import sys, torch, numpy as np
sys.path.insert(0, "benchmarks")  # run from the repository root
from accuracy import run_network
from ibmvs.model import load_model
from ibmvs.model.coarse_start import parse_coarse_start
from ibmvs.data.middlebury import load_stereo_motorcycle
torch.set_num_threads(2)
s = {k: v for k, v in load_stereo_motorcycle().items() if k != "disparity"}
gt = s["ref_depth"].numpy(); v = gt > 0
for w in sys.argv[1:]:
    model = load_model(w, "cpu").eval()
    out = []
    for cs in ("none", "2:2"):
        d = run_network(model, s, (8,), torch.device("cpu"), parse_coarse_start(cs))[0][8]
        r = np.abs(d - gt)[v] / gt[v]
        out.append("%s %.1f/%.1f/%.1f %.4f" % (cs, 100 * (r < .01).mean(), 100 * (r < .02).mean(), 100 * (r < .05).mean(), r.mean()))
    print(w, " | ".join(out), flush=True)
