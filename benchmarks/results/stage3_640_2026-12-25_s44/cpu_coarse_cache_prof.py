"""The per-call timing of the 2026-12-25 CPU check of the coarse-feature cache (run from the repo root with
PYTHONPATH=. or PYTHONPATH=carry/old: ``python cpu_coarse_cache_prof.py TAG``); see cpu_coarse_cache_timing.txt."""
import sys, time, collections
from ibmvs.model import IBMVS
T = collections.defaultdict(float); N = collections.Counter()
def wrap(name, fn, key):
    def w(self, *a, **k):
        t0 = time.perf_counter(); out = fn(self, *a, **k); dt = time.perf_counter() - t0
        kk = (name, key(a, k)); T[kk] += dt; N[kk] += 1
        return out
    return w
IBMVS.encode = wrap("encode", IBMVS.encode, lambda a, k: tuple(a[0].shape))
IBMVS.infer = wrap("infer", IBMVS.infer, lambda a, k: tuple(a[0].levels[0].shape[-2:]) + (k.get('start'), k.get('stop')))
from ibmvs_cli.main import cli
tag = sys.argv[1]
try:
    cli.main(["reconstruct", "--images", "/tmp/ct/scene5/images", "--sparse", "/tmp/ct/scene5/sparse/0", "--weights",
              "ibmvs/weights/ibmvs_default.pt", "--out", f"/tmp/ct/p_{tag}.ply", "--workspace", f"/tmp/ct/pws_{tag}",
              "--device", "cpu", "--coarse-start", "2:2", "--no-previews"], standalone_mode=False)
finally:
    for k in sorted(T, key=str): print(tag, k, N[k], round(T[k], 2))
