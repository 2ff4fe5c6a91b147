"""Peak tensor memory of one view's depth estimation, per chunking configuration, on any device.

``ibmvs bench`` reports ``torch.cuda.max_memory_allocated`` on a GPU; this script answers the
same question where no GPU is at hand: on the CPU it replays the profiler's allocation records
(:func:`ibmvs.memtrace.trace_peak`), on CUDA it reads ``max_memory_allocated``. One reference view
with ``S`` sources (random images: memory does not depend on content), ``T`` iterations (the
peak of one iteration is the peak of all: nothing but ``H`` and the confidence map outlives an
iteration), for each configuration of :attr:`IBMVS.source_chunk` / :attr:`IBMVS.image_chunk`:

    python benchmarks/tensor_peak.py --resolution 1984x1312 --json benchmarks/results/tensor_peak_cpu.json
    python benchmarks/tensor_peak.py --device cuda --dtype bfloat16   (an H100: benchmarks/README.md)

Counted: tensors allocated during the view, above what was allocated before it (the inputs and
the weights; their sizes are reported beside). CPU numbers are oneDNN's, not cuDNN's (different
scratch buffers), and CPU bfloat16 autocast keeps more in float32 than CUDA's, so on the CPU
float32 is the meaningful dtype.
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time

import torch

from ibmvs.bench import load_bench_model, parse_resolution
from ibmvs.geometry import intrinsic_matrix
from ibmvs.memtrace import trace_peak
from ibmvs.model import ViewCameras, auto_image_chunk, auto_source_chunk, estimate_depth, use_channels_last

#: (label, source_chunk, image_chunk); None = the automatic choice of reconstruct / bench.
CONFIGS = (("all sources, all images per batch", 0, 0), ("auto source chunk, all images", None, 0),
           ("auto source chunk, auto image chunk (default)", None, None))


def view_inputs(W: int, H: int, S: int, device: torch.device, seed: int = 0):
    """Random images and a sideways rig of ``S`` sources (baselines 0.1 .. 0.1 S)."""
    g = torch.Generator().manual_seed(seed)
    K = intrinsic_matrix(0.8 * W, 0.8 * W, W / 2, H / 2, torch.float32)
    ref = torch.rand(1, 3, H, W, generator=g).to(device)
    src = torch.rand(1, S, 3, H, W, generator=g).to(device)
    R = torch.eye(3).expand(1, S, 3, 3).contiguous()
    t = torch.tensor([[0.1 * (s + 1), 0.0, 0.0] for s in range(S)])[None]
    cams = ViewCameras(K[None], K.expand(1, S, 3, 3).contiguous(), R, t).to(device)
    return ref, src, cams, torch.tensor([1.0], device=device), torch.tensor([10.0], device=device)


def measure(model, inputs, iters: int, dtype: str, device: torch.device) -> dict:
    def view():
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=dtype == "bfloat16"):
            return estimate_depth(model, *inputs, iterations=iters)

    t0 = time.perf_counter()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        torch.cuda.reset_peak_memory_stats(device)
        before = torch.cuda.memory_allocated(device)
        view()
        torch.cuda.synchronize(device)
        peak, region = torch.cuda.max_memory_allocated(device) - before, None
    else:
        _, trace = trace_peak(view)
        peak, region = trace.peak_bytes, trace.peak_region
    return {"peak_bytes": int(peak), "peak_region": region, "seconds": round(time.perf_counter() - t0, 2)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--resolution", default="1984x1312")
    ap.add_argument("--sources", type=int, default=4)
    ap.add_argument("--iters", type=int, default=1)
    ap.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--configs", default="0,1,2", help="indices into CONFIGS")
    ap.add_argument("--json", default=None, help="write the results here")
    args = ap.parse_args(argv)
    W, H = parse_resolution(args.resolution)
    device = torch.device(args.device)
    model, _, _ = load_bench_model(None, device)
    inputs = view_inputs(W, H, args.sources, device)
    if use_channels_last(device):  # channels-last weights and reference image, as bench and reconstruct
        model.to(memory_format=torch.channels_last)
        inputs = (inputs[0].contiguous(memory_format=torch.channels_last), *inputs[1:])
    input_bytes = sum(x.numel() * x.element_size() for x in inputs[:2])
    weight_bytes = sum(p.numel() * p.element_size() for p in model.parameters())
    rows = []
    for i in (int(x) for x in args.configs.split(",")):
        label, sc, ic = CONFIGS[i]
        model.source_chunk = auto_source_chunk(H, W, args.sources) if sc is None else sc
        model.image_chunk = auto_image_chunk(H, W, args.sources + 1) if ic is None else ic
        row = {"config": label, "source_chunk": model.source_chunk, "image_chunk": model.image_chunk,
               **measure(model, inputs, args.iters, args.dtype, device)}
        rows.append(row)
        region = f" (peak in {row['peak_region']})" if row["peak_region"] else ""
        print(f"{label:48s} source_chunk {row['source_chunk']} image_chunk {row['image_chunk']}: "
              f"{row['peak_bytes'] / 1e9:6.3f} GB{region}, {row['seconds']} s", flush=True)
    result = {"resolution": [W, H], "sources": args.sources, "iters": args.iters, "dtype": args.dtype,
              "device": str(device), "machine": platform.processor() or platform.machine(),
              "torch": torch.__version__, "threads": torch.get_num_threads(),
              "measure": "torch.cuda.max_memory_allocated above the start" if device.type == "cuda"
              else "ibmvs.memtrace.trace_peak (profiler allocation records, tensor storage)",
              "input_bytes": input_bytes, "weight_bytes": weight_bytes, "rows": rows,
              "command": "python benchmarks/tensor_peak.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(result, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
