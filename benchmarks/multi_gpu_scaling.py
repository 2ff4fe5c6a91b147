"""How ``ibmvs reconstruct`` scales over the GPUs of one host (issue: multi-GPU scaling).

Renders one synthetic scene (or takes ``--scene``), reconstructs it once per rank count through
``torchrun --standalone --nproc-per-node N`` (one rank per GPU, NCCL; gloo ranks on the CPU with
``--device cpu``), each into a fresh workspace, and reports per count: the wall time of the
whole command (process start to exit), the depth and fusion times and the per-view depth times
from rank 0's ``ibmvs_summary.json``, the speed-up over the first count (1 GPU), and whether the
cloud is identical (same points in the same order, every PLY field) to that run's.

GPU machine (the issue's run; NVLink multicast stays off, as the machines require)::

    python3 benchmarks/multi_gpu_scaling.py --gpus 1,2,4,8 --views 48 --size 1984x1312 \
        --iters 9 --num-src 4 --dtype bfloat16 --out-dir $OUT/scaling

Counts above ``torch.cuda.device_count()`` are skipped (and listed as skipped). Writes
``scaling.json`` and ``scaling.md`` (the table) into ``--out-dir`` and prints the table.
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

#: NCCL settings the GPU machines require (NVLink multicast off); harmless on the CPU.
NCCL_ENV = {"NCCL_NVLS_ENABLE": "0", "TORCH_SYMM_MEM_DISABLE_MULTICAST": "1", "NVSHMEM_DISABLE_NVLS": "1"}


def _child_env(device: str) -> dict[str, str]:
    from ibmvs import distributed
    drop = (*distributed.TORCHRUN_ENV, distributed.FAIL_ENV)  # no inherited rank, no injected fault
    env = {k: v for k, v in os.environ.items() if k not in drop}
    env.update(NCCL_ENV)
    env.setdefault("PYTHONUNBUFFERED", "1")
    if device == "cpu":
        env["OMP_NUM_THREADS"] = "1"  # one thread per rank: the ranks share the cores
    return env


def _run(cmd: list[str], env: dict[str, str], log: Path) -> float:
    """Run ``cmd``, its output into ``log``; the wall time in seconds. Raises on a non-zero exit."""
    t0 = time.perf_counter()
    with open(log, "w") as f:
        proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        tail = log.read_text().strip().splitlines()[-5:]
        raise SystemExit(f"multi_gpu_scaling: {' '.join(cmd[:8])} ... exited {proc.returncode}; {log}:\n"
                         + "\n".join(tail))
    return wall


def same_cloud(a: Path, b: Path) -> tuple[bool, float | None]:
    """(identical, max |xyz difference| where both have the same point count, else None)."""
    from ibmvs.io import read_point_cloud
    ca, cb = read_point_cloud(a), read_point_cloud(b)
    if ca.keys() != cb.keys() or len(ca["xyz"]) != len(cb["xyz"]):
        return False, None
    identical = all(np.array_equal(ca[k], cb[k]) for k in ca)
    diff = float(np.abs(ca["xyz"].astype(np.float64) - cb["xyz"]).max()) if len(ca["xyz"]) else 0.0
    return identical, diff


def scaling_rows(runs: list[dict]) -> list[dict]:
    """Add the speed-ups over the first run (wall time and depth time) to each run's record."""
    base = runs[0]
    for r in runs:
        r["speedup_wall"] = base["wall_s"] / r["wall_s"]
        r["speedup_depth"] = base["depth_s"] / r["depth_s"]
    return runs


def markdown(result: dict) -> str:
    lines = [f"{result['views']} views at {result['size']}, S = {result['num_src']}, T = {result['iters']}, "
             f"{result['dtype']}, {result['device_name']}; `{result['command']}`", "",
             "| ranks (GPUs) | wall s | depth s | fusion s | depth s / view (mean) | views per rank | speed-up (wall) "
             "| speed-up (depth) | points | cloud identical to 1 |",
             "|---:|---:|---:|---:|---:|---|---:|---:|---:|---|"]
    for r in result["runs"]:
        lines.append(f"| {r['ranks']} | {r['wall_s']:.1f} | {r['depth_s']:.1f} | {r['fusion_s']:.1f} | "
                     f"{r['per_view_mean_s']:.3f} | {r['views_per_rank']} | {r['speedup_wall']:.2f} | "
                     f"{r['speedup_depth']:.2f} | {r['points']} | {r['identical_to_first']} |")
    if result["skipped"]:
        lines += ["", f"Skipped (more than the {result['devices_available']} devices here): {result['skipped']}"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gpus", default="1,2,4,8", help="rank counts, the first is the baseline")
    ap.add_argument("--views", type=int, default=48)
    ap.add_argument("--size", default="1984x1312")
    ap.add_argument("--kind", default="object", choices=("object", "room"))
    ap.add_argument("--seed", type=int, default=7100)
    ap.add_argument("--iters", type=int, default=9)
    ap.add_argument("--num-src", type=int, default=4)
    ap.add_argument("--dtype", default="bfloat16", choices=("float32", "bfloat16"))
    ap.add_argument("--device", default="cuda", choices=("cuda", "cpu"))
    ap.add_argument("--weights", default=None, help="checkpoint (default: the shipped weights)")
    ap.add_argument("--recon-args", default="", help="more `ibmvs reconstruct` options, e.g. '--preset eth3d_high'")
    ap.add_argument("--scene", type=Path, default=None, help="an existing scene (images/, sparse/0/)")
    ap.add_argument("--out-dir", type=Path, required=True)
    argv = sys.argv[1:] if argv is None else list(argv)
    args = ap.parse_args(argv)

    import torch
    counts = [int(c) for c in args.gpus.split(",") if c.strip()]
    available = torch.cuda.device_count() if args.device == "cuda" else os.cpu_count() or 1
    run_counts = [c for c in counts if c <= available]
    if not run_counts:
        raise SystemExit(f"multi_gpu_scaling: none of --gpus {args.gpus} fits the {available} devices here")
    args.out_dir.mkdir(parents=True, exist_ok=True)
    env = _child_env(args.device)
    py = sys.executable

    scene = args.scene
    if scene is None:  # rendered afresh: a scene left by an earlier call may have another size or view count
        scene = args.out_dir / "scene"
        shutil.rmtree(scene, ignore_errors=True)
        _run([py, "-m", "ibmvs_cli", "synth", "--out", str(scene), "--kind", args.kind, "--views", str(args.views),
              "--size", args.size.lower(), "--seed", str(args.seed), "--device", args.device],
             env, args.out_dir / "synth.log")
    longest = max(int(x) for x in args.size.lower().split("x"))  # full resolution: --max-size is the longest side
    recon = ["reconstruct", "--images", str(scene / "images"), "--sparse", str(scene / "sparse" / "0"),
             "--device", args.device, "--iters", str(args.iters), "--num-src", str(args.num_src),
             "--dtype", args.dtype, "--max-size", str(longest), "--no-previews"]
    if args.weights:
        recon += ["--weights", args.weights]
    recon += shlex.split(args.recon_args)
    if args.device == "cuda":  # build (or load) the CUDA ops once, outside the timed runs
        _run([py, "-c", "from ibmvs.ops import _ext; print('ext available:', _ext.available(True))"],
             env, args.out_dir / "ext_build.log")

    runs = []
    for n in run_counts:
        out = args.out_dir / f"ranks{n}" / "cloud.ply"
        ws = out.parent / "workspace"
        if ws.exists():
            shutil.rmtree(ws)
        out.parent.mkdir(parents=True, exist_ok=True)
        cmd = [py, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(n), "-m", "ibmvs_cli",
               *recon, "--out", str(out), "--workspace", str(ws)]
        wall = _run(cmd, env, out.parent / "reconstruct.log")
        s = json.loads((ws / "ibmvs_summary.json").read_text())
        per_view = list(s["per_view_s"].values())
        identical, diff = same_cloud(args.out_dir / f"ranks{run_counts[0]}" / "cloud.ply", out)
        runs.append({"ranks": n, "wall_s": wall, "depth_s": s["times_s"]["depth"], "fusion_s": s["times_s"]["fusion"],
                     "total_s": s["times_s"]["total"], "per_view_mean_s": float(np.mean(per_view)),
                     "per_view_median_s": float(np.median(per_view)), "views_per_rank": s["ranks"]["views_per_rank"],
                     "backend": s["ranks"]["backend"], "points": s["points"], "identical_to_first": identical,
                     "max_xyz_diff_to_first": diff})
        print(f"{n} rank(s): wall {wall:.1f} s, depth {s['times_s']['depth']:.1f} s, points {s['points']}, "
              f"identical to {run_counts[0]}: {identical}", flush=True)

    device_name = torch.cuda.get_device_name(0) if args.device == "cuda" else "CPU (gloo ranks)"
    result = {"views": sum(runs[0]["views_per_rank"]), "size": args.size, "num_src": args.num_src,
              "iters": args.iters, "dtype": args.dtype, "device": args.device, "device_name": device_name,
              "devices_available": available, "skipped": [c for c in counts if c > available],
              "torch": torch.__version__, "scene": str(scene), "command": " ".join(["python3", "benchmarks/multi_gpu_scaling.py", *argv]),
              "runs": scaling_rows(runs)}
    (args.out_dir / "scaling.json").write_text(json.dumps(result, indent=1))
    (args.out_dir / "scaling.md").write_text(markdown(result))
    print(markdown(result))
    return result


if __name__ == "__main__":
    main()
