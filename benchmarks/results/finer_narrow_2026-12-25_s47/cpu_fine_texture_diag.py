"""Same scenes and cameras (validation seeds, S = 1, 640x480), every material's pattern frequency multiplied
by K (finer texture, the same geometry and spans): the shipped network (2:2, T = 8) vs the plane sweep
under 1 %. Does the network lose more than a classical matcher when the texture gets finer in pixels?"""
import sys, torch, numpy as np
from dataclasses import replace
sys.path.insert(0, "benchmarks")
from accuracy import run_network, run_plane_sweep, AccuracyConfig
import ibmvs.data.synthetic.generate as gen
from ibmvs.model import load_model
from ibmvs.model.coarse_start import parse_coarse_start
torch.set_num_threads(2)
model = load_model(sys.argv[1], "cpu").eval(); dev = torch.device("cpu"); cfg = AccuracyConfig()
ks = [float(x) for x in sys.argv[2].split(",")]
orig = dict(gen._LAYOUTS)
def finer(k):
    def wrap(layout):
        def f(g):
            scene, rig = layout(g)
            m = scene.materials
            return replace(scene, materials=replace(m, freq=m.freq * k)), rig
        return f
    gen._LAYOUTS = {kind: (wrap(lay), views) for kind, (lay, views) in orig.items()}
tot = {}
for kind, seeds in (("object", range(500, 504)), ("room", range(500, 503))):
    for seed in seeds:
        row = []
        for k in ks:
            finer(k)
            s = gen.sample_training_batch(kind, 1, 640, 480, torch.Generator().manual_seed(seed), "cpu")
            gt = s["ref_depth"].numpy(); v = gt > 0
            net = run_network(model, s, (8,), dev, parse_coarse_start("2:2"))[0][8]
            ps, _ = run_plane_sweep(s, cfg, dev)
            a, p = [(np.abs(x - gt) < .01 * gt)[v] for x in (net, ps)]
            t = tot.setdefault((kind, k), np.zeros(3)); t += [a.sum(), p.sum(), v.sum()]
            row.append("K %g: net %.1f ps %.1f" % (k, 100 * a.mean(), 100 * p.mean()))
        print(kind, seed, " | ".join(row), flush=True)
for (kind, k), t in tot.items(): print(kind, k, "net %.1f ps %.1f" % (100 * t[0] / t[2], 100 * t[1] / t[2]))
