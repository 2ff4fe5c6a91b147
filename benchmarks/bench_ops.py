"""Benchmark of the hot-path ops: compiled extension (ibmvs.ops._ext) vs the pure-PyTorch reference.

GPU (default 1984x1312, C = Cout = 8, N = 4 pairs, i.e. one reference view with S = 4 sources):
  * epipolar deformable convolution, forward and forward+backward: time, peak memory above the
    inputs (torch.cuda.max_memory_allocated), achieved FLOP rate, speed-up;
  * hypothesis update (+ fusion) with and without writing H_s, and the entropy: achieved
    bandwidth vs a measured device-to-device copy;
CPU (default 640x480, same channels): the same ops, C++ vs PyTorch.

Prints a table and writes JSON (``--json``). Numbers are only what this script measures; the
floors it prints are the formulas of benchmarks/OPS.md evaluated for the chosen sizes.

    python benchmarks/bench_ops.py --json benchmarks/results_gpu.json
    python benchmarks/bench_ops.py --device cpu --reps 3
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import sys
import time

import torch

from ibmvs.geometry import intrinsic_matrix, quaternion_to_rotation
from ibmvs.ops import _ext
from ibmvs.ops import _torch_impl as ref

TAPS = 25


# ----------------------------------------------------------------------------------- inputs
def conv_inputs(N, C, Cout, H, W, device, dtype, seed=0):
    """Features at the reference size, a forward-facing rig with moderate baselines."""
    g = torch.Generator().manual_seed(seed)
    K = intrinsic_matrix(0.8 * W, 0.8 * W, W / 2, H / 2, torch.float64)
    q = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64) + 0.02 * torch.randn(N, 4, generator=g, dtype=torch.float64)
    R = quaternion_to_rotation(q)
    t = 0.1 * torch.randn(N, 3, generator=g, dtype=torch.float64)
    inv = 0.25 + 0.75 * torch.rand(N, 1, H, W, generator=g)
    f32 = dict(device=device, dtype=torch.float32)
    return dict(
        src_feat=torch.randn(N, C, H, W, generator=g).to(device=device, dtype=dtype),
        inv_depth=inv.to(**f32),
        K_ref_inv=torch.linalg.inv(K).expand(N, 3, 3).to(**f32).contiguous(),
        K_src=K.expand(N, 3, 3).to(**f32).contiguous(),
        R=R.to(**f32),
        t=t.to(**f32),
        weight=(torch.randn(Cout, C, TAPS, generator=g) / math.sqrt(C * TAPS)).to(device=device, dtype=dtype),
        bias=torch.randn(Cout, generator=g).to(device=device, dtype=dtype),
    )


def update_inputs(B, S, H, W, device, mask_dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (
        (0.25 + 0.5 * torch.rand(B, 1, H, W, generator=g)).to(device),
        torch.rand(B, S, H, W, generator=g).to(device=device, dtype=mask_dtype),
        torch.randn(B, S, H, W, generator=g).to(device=device, dtype=mask_dtype),
        torch.full((B,), -0.05).to(device),
    )


# ----------------------------------------------------------------------------------- timing
def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


CPU_CLOCK = time.perf_counter  # --cpu-timer process: time.process_time (CPU time of this process)


def timeit(fn, device, reps, warmup):
    """Median time in ms (CUDA: events around each call; CPU: CPU_CLOCK)."""
    for _ in range(warmup):
        fn()
    sync(device)
    times = []
    for _ in range(reps):
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end))
        else:
            t0 = CPU_CLOCK()
            fn()
            times.append(1e3 * (CPU_CLOCK() - t0))
    return statistics.median(times)


def peak_mib(fn, device):
    """Peak allocated memory above what was allocated before the call, in MiB (CUDA only)."""
    if device.type != "cuda":
        return None
    sync(device)
    torch.cuda.empty_cache()
    base = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    fn()
    sync(device)
    return (torch.cuda.max_memory_allocated(device) - base) / 2**20


def copy_bandwidth(device, reps, warmup, mib=1024):
    x = torch.empty(mib * 2**20 // 4, dtype=torch.float32, device=device)
    y = torch.empty_like(x)
    ms = timeit(lambda: y.copy_(x), device, reps, warmup)
    return 2 * x.numel() * 4 / (ms * 1e-3) / 1e9


# ----------------------------------------------------------------------------------- floors
def conv_counts(N, C, Cout, H, W, Hs, Ws, elt):
    """(forward FLOPs, forward bytes, backward FLOPs, backward bytes): the formulas of OPS.md."""
    P = N * H * W
    flops_fwd = P * TAPS * (2 * C * Cout + 8 * C)
    bytes_fwd = N * C * Hs * Ws * elt + P * 4 + N * Cout * H * W * elt
    flops_bwd = P * TAPS * (4 * C * Cout + 16 * C)
    accum = 4 if elt < 4 else elt
    bytes_bwd = N * Cout * H * W * elt + N * C * Hs * Ws * elt + P * 4 + N * C * Hs * Ws * (2 * accum + elt)
    return flops_fwd, bytes_fwd, flops_bwd, bytes_bwd


def update_bytes(B, S, H, W, mask_elt, write_s, mean=False):
    P = B * H * W
    return P * (4 + S * mask_elt * (1 if mean else 2) + 4 + (S * 4 if write_s else 0))


# ----------------------------------------------------------------------------------- runs
def bench_conv(rows, device, dtype, N, C, Cout, H, W, reps, warmup, with_reference):
    inp = conv_inputs(N, C, Cout, H, W, device, dtype)
    elt = torch.finfo(dtype).bits // 8
    flops_f, bytes_f, flops_b, bytes_b = conv_counts(N, C, Cout, H, W, H, W, elt)
    impls = [("ext", _ext.epipolar_deform_conv)] + ([("torch", ref.epipolar_deform_conv)] if with_reference else [])
    results = {}
    if device.type == "cuda":  # the channels-last (NHWC) kernel, forward only (the CUDA default; forced on for this row)
        os.environ["IBMVS_NHWC_KERNEL"] = "1"
        nhwc = dict(inp, src_feat=inp["src_feat"].contiguous(memory_format=torch.channels_last))
        with torch.no_grad():
            fwd = lambda: _ext.epipolar_deform_conv(**nhwc)  # noqa: E731
            ms = timeit(fwd, device, reps, warmup)
            mem = peak_mib(fwd, device)
        rows.append(dict(op="deform_conv fwd", impl="ext NHWC", device=str(device), dtype=str(dtype).split(".")[-1],
                         size=f"{W}x{H}", N=N, C=C, Cout=Cout, ms=ms, peak_mib=mem,
                         gflops=flops_f / (ms * 1e-3) / 1e9, gbps=bytes_f / (ms * 1e-3) / 1e9))
        results[("fwd", "ext NHWC")] = rows[-1]
    for name, fn in impls:
        with torch.no_grad():
            fwd = lambda: fn(**inp)  # noqa: E731
            ms = timeit(fwd, device, reps, warmup)
            mem = peak_mib(fwd, device)
        rows.append(dict(op="deform_conv fwd", impl=name, device=str(device), dtype=str(dtype).split(".")[-1],
                         size=f"{W}x{H}", N=N, C=C, Cout=Cout, ms=ms, peak_mib=mem,
                         gflops=flops_f / (ms * 1e-3) / 1e9, gbps=bytes_f / (ms * 1e-3) / 1e9))
        results[("fwd", name)] = rows[-1]

        src = inp["src_feat"].clone().requires_grad_(True)
        w = inp["weight"].clone().requires_grad_(True)
        b = inp["bias"].clone().requires_grad_(True)
        args = dict(inp, src_feat=src, weight=w, bias=b)
        cot = torch.randn(N, Cout, H, W, device=device, dtype=dtype)

        def fwd_bwd():
            out = fn(**args)
            torch.autograd.grad(out, (src, w, b), cot)

        ms = timeit(fwd_bwd, device, reps, warmup)
        mem = peak_mib(fwd_bwd, device)
        rows.append(dict(op="deform_conv fwd+bwd", impl=name, device=str(device), dtype=str(dtype).split(".")[-1],
                         size=f"{W}x{H}", N=N, C=C, Cout=Cout, ms=ms, peak_mib=mem,
                         gflops=(flops_f + flops_b) / (ms * 1e-3) / 1e9, gbps=(bytes_f + bytes_b) / (ms * 1e-3) / 1e9))
        results[("fwdbwd", name)] = rows[-1]
        del src, w, b, args, cot
    if with_reference:
        # error against the float32 reference on the same (rounded) inputs: the pure-PyTorch op run
        # in float16/bfloat16 places its samples with a grid of that precision, so it is no oracle there
        exact = {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in inp.items()}
        with torch.no_grad():
            oracle = ref.epipolar_deform_conv(**exact).float()
            for name, fn, args in (("ext", _ext.epipolar_deform_conv, inp), ("torch", ref.epipolar_deform_conv, inp),
                                   ("ext NHWC", _ext.epipolar_deform_conv,
                                    dict(inp, src_feat=inp["src_feat"].contiguous(memory_format=torch.channels_last)))):
                if ("fwd", name) in results:
                    err = (fn(**args).float() - oracle).abs()
                    results[("fwd", name)]["max_abs_err_vs_fp32"] = err.max().item()
                    results[("fwd", name)]["rel_err_vs_fp32"] = (err.norm() / oracle.norm()).item()
        for kind in ("fwd", "fwdbwd"):
            r = results[(kind, "torch")]
            for impl in ("ext", "ext NHWC"):
                e = results.get((kind, impl))
                if e is None:
                    continue
                e["speedup_vs_torch"] = r["ms"] / e["ms"]
                if e["peak_mib"] and r["peak_mib"]:
                    e["memory_ratio_vs_torch"] = r["peak_mib"] / e["peak_mib"]
    return rows


def bench_update(rows, device, B, S, H, W, reps, warmup, copy_gbps, with_reference, mask_dtype=torch.float32):
    inv, masks, logits, step = update_inputs(B, S, H, W, device, mask_dtype)
    elt = torch.finfo(mask_dtype).bits // 8
    def ext_update(write_s, vectorize):
        return lambda: _ext.hypothesis_update_fused(inv, masks, logits, step, "wnet", write_s, vectorize)

    cases = [("ext (H_next only)", ext_update(False, False), False), ("ext (H_next + H_s)", ext_update(True, False), True)]
    if device.type == "cuda":  # the 4-pixels-per-thread variant (the CUDA default in the model; IBMVS_VEC_UPDATE=0 is off)
        cases += [("ext 4-px (H_next only)", ext_update(False, True), False),
                  ("ext 4-px (H_next + H_s)", ext_update(True, True), True)]
    if with_reference:
        cases.append(("torch", lambda: ref.hypothesis_update(inv, masks, logits, step, "wnet"), True))
    for name, fn, write_s in cases:
        with torch.no_grad():
            ms = timeit(fn, device, reps, warmup)
            mem = peak_mib(fn, device)
        gbps = update_bytes(B, S, H, W, elt, write_s) / (ms * 1e-3) / 1e9
        rows.append(dict(op="hypothesis_update", impl=name, device=str(device), dtype=str(mask_dtype).split(".")[-1],
                         size=f"{W}x{H}", N=B, C=S, Cout=None, ms=ms, peak_mib=mem, gbps=gbps,
                         fraction_of_copy=(gbps / copy_gbps) if copy_gbps else None))
    m = masks.reshape(B * S, 1, H, W)
    cases = [("ext", lambda: _ext.entropy(m)), ("ext sigmoid+entropy", lambda: _ext.sigmoid_entropy(m))]
    if with_reference:
        cases.append(("torch", lambda: ref.entropy(m)))
    for name, fn in cases:
        with torch.no_grad():
            ms = timeit(fn, device, reps, warmup)
        nbytes = m.numel() * elt * (3 if "sigmoid" in name else 2)
        gbps = nbytes / (ms * 1e-3) / 1e9
        rows.append(dict(op="entropy", impl=name, device=str(device), dtype=str(mask_dtype).split(".")[-1],
                         size=f"{W}x{H}", N=B * S, C=1, Cout=None, ms=ms, peak_mib=None, gbps=gbps,
                         fraction_of_copy=(gbps / copy_gbps) if copy_gbps else None))
    return rows


def print_table(rows):
    cols = [("op", 20), ("impl", 20), ("device", 7), ("dtype", 9), ("size", 10), ("ms", 10), ("peak_mib", 10),
            ("gflops", 9), ("gbps", 9), ("fraction_of_copy", 8), ("speedup_vs_torch", 8), ("memory_ratio_vs_torch", 8)]
    heads = {"fraction_of_copy": "of copy", "speedup_vs_torch": "speedup", "memory_ratio_vs_torch": "mem x",
             "peak_mib": "peak MiB", "gflops": "GFLOP/s", "gbps": "GB/s"}
    print("  ".join(heads.get(c, c).ljust(w) for c, w in cols))
    for r in rows:
        cells = []
        for c, w in cols:
            v = r.get(c)
            if v is None:
                s = "-"
            elif isinstance(v, float):
                s = f"{v:.3f}" if c in ("ms", "fraction_of_copy") else f"{v:.1f}"
            else:
                s = str(v)
            cells.append(s.ljust(w))
        print("  ".join(cells))


def parse_size(text):
    w, h = (int(v) for v in text.lower().split("x"))
    return w, h


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", choices=["auto", "cuda", "cpu"], default="auto",
                   help="auto: the GPU section on CUDA when available, and always the CPU section")
    p.add_argument("--size", default="1984x1312", help="GPU reference size WxH")
    p.add_argument("--cpu-size", default="640x480", help="CPU reference size WxH")
    p.add_argument("--pairs", type=int, default=4, help="N = B * S pairs of the deformable convolution")
    p.add_argument("--sources", type=int, default=4, help="S of the update (B = 1)")
    p.add_argument("--channels", type=int, default=8)
    p.add_argument("--cout", type=int, default=8)
    p.add_argument("--dtypes", default="float32,float16,bfloat16", help="GPU feature dtypes")
    p.add_argument("--reps", type=int, default=20)
    p.add_argument("--cpu-reps", type=int, default=3)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--no-reference", action="store_true", help="skip the pure-PyTorch timings")
    p.add_argument("--no-cpu", action="store_true", help="skip the CPU section")
    p.add_argument("--cpu-threads", type=int, default=None, help="torch.set_num_threads for the CPU section")
    p.add_argument("--cpu-timer", choices=["wall", "process"], default="wall",
                   help="process: CPU time of the process (steadier on a shared machine; use with --cpu-threads 1)")
    p.add_argument("--json", default=None, help="write the rows and the setup here")
    a = p.parse_args(argv)
    global CPU_CLOCK
    CPU_CLOCK = time.process_time if a.cpu_timer == "process" else time.perf_counter

    _ext.available(required=True)
    rows = []
    meta = dict(command=" ".join([sys.executable] + sys.argv), torch=torch.__version__, cuda=torch.version.cuda,
                python=platform.python_version(), cpu_threads=torch.get_num_threads(), ext_has_cuda=_ext.has_cuda())
    with_ref = not a.no_reference
    if a.device in ("auto", "cuda") and torch.cuda.is_available():
        dev = torch.device("cuda")
        meta["gpu"] = torch.cuda.get_device_name(dev)
        copy = copy_bandwidth(dev, a.reps, a.warmup)
        meta["copy_gbps"] = copy
        rows.append(dict(op="copy (d2d)", impl="torch", device="cuda", dtype="float32", size="1 GiB", ms=None,
                         peak_mib=None, gbps=copy, fraction_of_copy=1.0))
        W, H = parse_size(a.size)
        for name in a.dtypes.split(","):
            bench_conv(rows, dev, getattr(torch, name.strip()), a.pairs, a.channels, a.cout, H, W, a.reps, a.warmup,
                       with_ref)
        bench_update(rows, dev, 1, a.sources, H, W, a.reps, a.warmup, copy, with_ref)
        bench_update(rows, dev, 1, a.sources, H, W, a.reps, a.warmup, copy, with_ref, torch.float16)
    elif a.device == "cuda":
        p.error("--device cuda but no CUDA device is available")
    if not a.no_cpu and a.device in ("auto", "cpu"):
        W, H = parse_size(a.cpu_size)
        cpu = torch.device("cpu")
        if a.cpu_threads:
            torch.set_num_threads(a.cpu_threads)
        meta.update(cpu_threads=torch.get_num_threads(), cpu_timer=a.cpu_timer)
        bench_conv(rows, cpu, torch.float32, a.pairs, a.channels, a.cout, H, W, a.cpu_reps, 1, with_ref)
        bench_update(rows, cpu, 1, a.sources, H, W, a.cpu_reps, 1, None, with_ref)
    print_table(rows)
    for r in rows:
        if "max_abs_err_vs_fp32" in r:
            print(f"{r['impl']:>9} {r['device']} {r['dtype']:>8}: vs the float32 reference max |err| "
                  f"{r['max_abs_err_vs_fp32']:.3g}, ||err|| / ||ref|| {r['rel_err_vs_fp32']:.2g}")
    if a.json:
        with open(a.json, "w", encoding="utf-8") as fh:
            json.dump(dict(meta=meta, rows=rows), fh, indent=1)
        print(f"wrote {a.json}")


if __name__ == "__main__":
    main()
