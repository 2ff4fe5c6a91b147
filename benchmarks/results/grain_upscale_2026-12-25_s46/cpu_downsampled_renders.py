import sys, torch, numpy as np, torch.nn.functional as F
sys.path.insert(0, "benchmarks")  # run from the repository root
from accuracy import run_network
from ibmvs.model import load_model
from ibmvs.data.datasets import synthetic_sample
torch.set_num_threads(2)
model = load_model("ibmvs/weights/ibmvs_default.pt", "cpu").eval()
tot = {}
for kind, seeds in (("object", range(500, 504)), ("room", range(500, 503))):
    for seed in seeds:
        a = synthetic_sample(kind, seed, 1, 640, 480, "cpu")
        b = synthetic_sample(kind, seed, 1, 1280, 960, "cpu")
        assert torch.allclose(b["ref_K"][:2] / 2, a["ref_K"][:2], rtol=1e-5), (b["ref_K"], a["ref_K"])
        d2 = dict(a); d2["ref_image"] = F.avg_pool2d(b["ref_image"][None], 2)[0]; d2["src_images"] = F.avg_pool2d(b["src_images"], 2)
        gt = a["ref_depth"].numpy(); v = gt > 0
        row = []
        for name, s in (("direct", a), ("down2", d2)):
            d = run_network(model, s, (8,), torch.device("cpu"), ())[0][8]
            ok = (np.abs(d - gt) < .01 * gt)[v]
            t = tot.setdefault((kind, name), [0, 0]); t[0] += ok.sum(); t[1] += v.sum(); row.append(100 * ok.mean())
        print(kind, seed, "direct %.1f down2 %.1f" % tuple(row), flush=True)
for k, (x, n) in tot.items(): print(k, "%.1f" % (100 * x / n))
