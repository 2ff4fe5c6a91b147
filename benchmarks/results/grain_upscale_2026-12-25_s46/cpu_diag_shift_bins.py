"""Diagnostic: under-1% share by epipolar pixel shift per 1 % of depth, network (S=1) vs plane sweep."""
import sys, torch, numpy as np
sys.path.insert(0, "benchmarks")  # run from the repository root
from accuracy import run_network, run_plane_sweep, AccuracyConfig
from ibmvs.data.datasets import synthetic_sample
from ibmvs.model import load_model, DEFAULT_WEIGHTS
from ibmvs.geometry import pixel_centers, backproject, project, transform
torch.set_num_threads(2)
W = sys.argv[1] if len(sys.argv) > 1 else DEFAULT_WEIGHTS
model = load_model(W, "cpu").eval()
dev = torch.device("cpu")
EDGES = [0, 0.4, 0.7, 1.0, 1.5, 2.5, 4, 1e9]
def shift_per_pct(s):
    d = s["ref_depth"]; H, Wd = d.shape
    uv = pixel_centers(H, Wd).reshape(1, -1, 2)
    Kinv = torch.linalg.inv(s["ref_K"])[None]
    out = []
    for f in (1.0, 1.01):
        X = backproject(uv, (d.reshape(1, -1) * f).clamp_min(1e-6), Kinv)
        Xs = transform(X, s["rel_R"][:1], s["rel_t"][:1])
        p, _ = project(Xs, s["src_K"][:1])
        out.append(p)
    return (out[1] - out[0]).norm(dim=-1).reshape(H, Wd).numpy()
cfg = AccuracyConfig()
def run(name, s, acc):
    gt = s["ref_depth"].numpy(); valid = gt > 0
    sh = shift_per_pct(s)
    depths, _ = run_network(model, s, (8,), dev, ())
    net = depths[8]
    ps, _ = run_plane_sweep(s, cfg, dev)
    for m, pred in (("net", net), ("ps", ps)):
        ok = np.abs(pred - gt) < 0.01 * gt
        for b in range(len(EDGES) - 1):
            sel = valid & (sh >= EDGES[b]) & (sh < EDGES[b + 1])
            a = acc.setdefault(m, np.zeros((len(EDGES) - 1, 2)))
            a[b] += [ok[sel].sum(), sel.sum()]
    print(name, "net %.1f ps %.1f  median shift %.2f" % (100 * (np.abs(net - gt) < .01 * gt)[valid].mean(),
          100 * (np.abs(ps - gt) < .01 * gt)[valid].mean(), np.median(sh[valid])), flush=True)
def report(tag, acc):
    for b in range(len(EDGES) - 1):
        n = acc["net"][b]; p = acc["ps"][b]
        if n[1]: print(f"{tag} shift [{EDGES[b]},{EDGES[b+1]}) px: share {n[1]/acc['net'][:,1].sum()*100:5.1f}%  net {100*n[0]/n[1]:5.1f}  ps {100*p[0]/p[1]:5.1f}")
from ibmvs.data.middlebury import load_stereo_motorcycle
acc = {}
s = {k: v for k, v in load_stereo_motorcycle().items() if k != "disparity"}
run("moto", s, acc); report("moto", acc)
for kind in ("object", "room"):
    acc = {}
    for seed in range(500, 500 + int(sys.argv[2] if len(sys.argv) > 2 else 6)):
        s = synthetic_sample(kind, seed, 1, 640, 480, "cpu")
        run(f"{kind} {seed}", s, acc)
    report(kind, acc)
