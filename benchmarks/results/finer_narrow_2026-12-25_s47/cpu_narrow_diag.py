"""Same scenes (validation seeds, S = 1, 640x480), sources at full and at shrunk baselines (factor b):
network (shipped, no coarse start, T = 8) vs plane sweep under 1 %, and the span of the range in px."""
import sys, torch, numpy as np
sys.path.insert(0, "benchmarks"); sys.path.insert(0, "benchmarks/results/finer_narrow_2026-12-25_s47")
from accuracy import run_network, run_plane_sweep, AccuracyConfig
from cpu_span import span
import ibmvs.data.synthetic.generate as gen
from ibmvs.data.datasets import synthetic_sample
from ibmvs.model import load_model
torch.set_num_threads(2)
model = load_model(sys.argv[1], "cpu").eval(); dev = torch.device("cpu"); cfg = AccuracyConfig()
bs = [float(x) for x in sys.argv[2].split(",")]
tot = {}
for kind, seeds in (("object", range(500, 504)), ("room", range(500, 503))):
    for seed in seeds:
        row = []
        for b in bs:
            gen.NARROW_BASELINE_RANGE = (b, b)
            g = torch.Generator().manual_seed(seed)
            s = gen.sample_training_batch(kind, 1, 640, 480, g, "cpu", narrow=1.0)
            gt = s["ref_depth"].numpy(); v = gt > 0
            net = run_network(model, s, (8,), dev, ())[0][8]
            ps, _ = run_plane_sweep(s, cfg, dev)
            a, p = [(np.abs(x - gt) < .01 * gt)[v] for x in (net, ps)]
            t = tot.setdefault((kind, b), np.zeros(3)); t += [a.sum(), p.sum(), v.sum()]
            row.append("b %.2f span %.0f px: net %.1f ps %.1f" % (b, np.median(span(s)), 100 * a.mean(), 100 * p.mean()))
        print(kind, seed, " | ".join(row), flush=True)
for (kind, b), t in tot.items(): print(kind, b, "net %.1f ps %.1f" % (100 * t[0] / t[2], 100 * t[1] / t[2]))
