"""Synthetic S = 1 pairs with short epipolar spans (validation seeds, 640x480; sources at full baselines and
shrunk by 0.3): the shipped network at x1 and magnified by F (accuracy.upscale_sample, back to the GT grid by
accuracy.to_gt_grid 'area'), 2:2 coarse start, T = 8, under 1 %. Does magnifying help short spans beyond the
motorcycle?"""
import sys, torch, numpy as np
sys.path.insert(0, "benchmarks"); sys.path.insert(0, "benchmarks/results/finer_narrow_2026-12-25_s47")
from accuracy import run_network, upscale_sample, to_gt_grid
from cpu_span import span
import ibmvs.data.synthetic.generate as gen
from ibmvs.model import load_model
from ibmvs.model.coarse_start import parse_coarse_start
torch.set_num_threads(2)
model = load_model(sys.argv[1], "cpu").eval(); dev = torch.device("cpu")
F_ = float(sys.argv[2])
cases = [("object", 501, 1.0), ("room", 501, 1.0), ("object", 500, 0.3), ("object", 501, 0.3), ("object", 502, 0.3),
         ("object", 503, 0.3), ("room", 500, 0.3), ("room", 501, 0.3)]
tot = np.zeros(3)
for kind, seed, b in cases:
    gen.NARROW_BASELINE_RANGE = (b, b)
    s = gen.sample_training_batch(kind, 1, 640, 480, torch.Generator().manual_seed(seed), "cpu", narrow=1.0)
    gt = s["ref_depth"].numpy(); v = gt > 0
    r = []
    for f in (1.0, F_):
        t = upscale_sample(s, f)
        d = run_network(model, t, (8,), dev, parse_coarse_start("2:2"))[0][8]
        d = to_gt_grid(d, *gt.shape, "area")
        r.append((np.abs(d - gt) < .01 * gt)[v])
    tot += [r[0].sum(), r[1].sum(), v.sum()]
    print(f"{kind} {seed} b {b} span {np.median(span(s)):.0f} px: x1 {100 * r[0].mean():.1f}  x{F_:g} {100 * r[1].mean():.1f}", flush=True)
print(f"pooled: x1 {100 * tot[0] / tot[2]:.1f}  x{F_:g} {100 * tot[1] / tot[2]:.1f}")
