"""The speed/memory table of issue 7, measured in one run on one card, with the floor.

Sweeps pure-PyTorch vs extension ops x float32 vs bfloat16 x the paper's four resolutions
(1984x1312, 1920x1056, 1152x864, 928x512; S = 4, T = 9) with :func:`ibmvs.bench.run_bench`, and
measures the floor of the card:

* the matmul rate (8192^3 in bfloat16, strict float32 and TF32) and the device-to-device copy
  rate (read + write bytes) of the card (:func:`ibmvs.bench.measure_device_rates`);
* the FLOPs of a view (:class:`torch.utils.flop_counter.FlopCounterMode` on the real network at a
  proxy size, scaled by pixels; the deformable convolutions' analytic ``2 C Cout 25`` per pixel
  is checked against the counter) and the minimum bytes moved per view under a per-layer model
  (each convolution reads its input and weights once and writes its output once; everything
  else fused; see :func:`ibmvs.bench.count_view_work`);
* per configuration ``floor = max(FLOPs / matmul rate, bytes / copy rate)`` and the measured
  time as a multiple of it.

Each configuration runs in its own try/except (an OOM or error is recorded, the sweep goes on),
with the CUDA cache emptied in between; configurations that would not finish inside
``--max-minutes`` are recorded as skipped. The JSON is rewritten after every configuration
(``<out>/<card>_<date>[_quick].json``); a markdown table goes to stdout, progress to stderr.

    python benchmarks/bench_depth.py                      # full sweep (CUDA)
    python benchmarks/bench_depth.py --quick --max-minutes 5
    python benchmarks/bench_depth.py --device cpu --quick --resolutions 128x96 --no-levers   # smoke test
"""
from __future__ import annotations

import datetime
import re
import time
from pathlib import Path

import click
import torch

from ibmvs import ops
from ibmvs.errors import IbmvsError
from ibmvs.bench import (STAGES, BenchConfig, count_view_work, device_info, load_bench_model,
                         measure_device_rates, parse_resolution, prepare_scene, release_memory, run_bench, view_floor)
from ibmvs.device import resolve_device
from ibmvs.io import strict_json

RESOLUTIONS = ((1984, 1312), (1920, 1056), (1152, 864), (928, 512))
QUICK_RESOLUTIONS = ((1984, 1312), (928, 512))
#: (backend, dtype) in the order they run at each resolution (most important first)
PATHS = (("ext", "bfloat16"), ("ext", "float32"), ("torch", "bfloat16"), ("torch", "float32"))
#: lever settings measured after the sweep (largest resolution, backend auto, bfloat16); a setting
#: left out takes the default that the main table uses (cudnn.benchmark on; channels-last on CUDA
#: and the source chunk by image size, as ``ibmvs reconstruct``)
LEVERS = ({"channels_last": False, "source_chunk": 0}, {"channels_last": True, "source_chunk": 0},
          {"channels_last": True, "source_chunk": 2}, {"channels_last": True, "source_chunk": 1},
          {"channels_last": False, "source_chunk": 1}, {"cudnn_benchmark": False})


def log(msg: str) -> None:
    click.echo(msg, err=True)


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_") or "device"


def _ext_status() -> str | None:
    """None when the extension loads, else why not."""
    try:
        return None if ops.resolved_backend("ext") == "ext" else "the extension is not available"
    except Exception as exc:  # noqa: BLE001 - whatever the loader raises, record it
        return f"the extension cannot be loaded ({type(exc).__name__}: {str(exc).splitlines()[0][:200] if str(exc) else ''})"


def _summary(report: dict, floor: dict) -> dict:
    """The table row of one run."""
    t = report["time"]["view_ms"]
    stages = report["stages"] or {}
    key = "device_ms" if report["device"]["device"].startswith("cuda") else "cpu_ms"
    return {
        "status": "ok",
        "backend": report["backend"],
        "view_ms": t,
        "view_ms_all": report["time"]["view_ms_all"],
        "peak_allocated_bytes": report["memory"]["peak_allocated_bytes"],
        "peak_reserved_bytes": report["memory"]["peak_reserved_bytes"],
        "under": report["accuracy"]["under"],
        "abs_rel": report["accuracy"]["abs_rel"],
        "fusion_ms": (report["fusion"] or {}).get("ms"),
        "stages_ms": {s: stages[s][key] for s in STAGES} if stages else None,
        "floor": floor,
        "x_floor": t / 1e3 / floor["floor_s"] if floor else None,
        "levers": report["levers"],
        "report": report,
    }


def _fmt(x, spec=".1f"):
    return "-" if x is None else format(x, spec)


def markdown(results: dict) -> str:
    """The tables of the results as markdown."""
    d, r, w = results["device"], results.get("rates") or {}, results.get("work") or {}
    out = [f"## ibmvs depth benchmark on {d.get('name', d['device'])} ({results['date']})", ""]
    out.append(f"torch {d['torch']}, CUDA {d['cuda']}, cudnn.allow_tf32={d['cudnn_allow_tf32']}, "
               f"matmul.allow_tf32={d['matmul_allow_tf32']}; S={results['sources']}, T={results['iters']}; "
               f"weights: {results['weights']}")
    for msg in results["warnings"]:
        out.append(f"**{msg}**")
    if r:
        out.append(f"Card: matmul {r['matmul_bf16_flops'] / 1e12:.0f} TFLOP/s bf16, {r['matmul_tf32_flops'] / 1e12:.0f} "
                   f"TF32, {r['matmul_fp32_flops'] / 1e12:.0f} fp32 ({r['matmul_n']}^3); copy "
                   f"{r['copy_bytes_per_s'] / 1e9:.0f} GB/s (read + write).")
    if w:
        px = 1984 * 1312
        passes = sum(v for k, v in w["flops_per_pixel_by_stage"].items() if k[:4] in ("dnet", "wnet"))
        out.append(f"Work at 1984x1312: {w['flops_per_pixel'] * px / 1e12:.2f} TFLOP per view, "
                   f"{passes * px / 2 / (results['sources'] * results['iters']) / 1e12:.3f} TMAC per D-Net + W-Net pass "
                   f"(reference terms included); deformable conv {w['deform_flops_per_pixel_analytic'] * px / 1e12:.2f} "
                   f"TFLOP analytic, {'seen' if w['deform_seen_by_counter'] else 'NOT seen'} by the FLOP counter; "
                   f"per-layer traffic {w['elements_per_pixel'] * px * 2 / 1e9:.1f} GB (bf16) / "
                   f"{w['elements_per_pixel'] * px * 4 / 1e9:.1f} GB (fp32) per view.")
    out += ["", "| resolution | ops (asked→ran) | dtype | ms / view | peak alloc GB | <1 % | <2 % | <5 % | Δ<1 % vs fp32 (pp) "
            "| abs rel | fusion ms | FLOP floor ms | byte floor ms | × floor | status |",
            "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    rows = results["configs"]
    fp32 = {(c["resolution"], c["requested_backend"]): c for c in rows if c["dtype"] == "float32" and c["status"] == "ok"}
    for c in rows:
        ok = c["status"] == "ok"
        fl = c.get("floor") or {}
        delta = "-"
        ref = fp32.get((c["resolution"], c["requested_backend"]))
        if ok and c["dtype"] == "bfloat16" and ref and c["under"]["1%"] is not None and ref["under"]["1%"] is not None:
            delta = f"{100 * (c['under']['1%'] - ref['under']['1%']):+.2f}"
        pct = lambda k: _fmt(100 * c["under"][k], ".2f") if ok and c["under"][k] is not None else "-"  # noqa: E731
        out.append("| " + " | ".join([
            c["resolution"], f"{c['requested_backend']}→{c.get('backend', '-')}", c["dtype"],
            _fmt(c.get("view_ms")) if ok else "-",
            _fmt((c.get("peak_allocated_bytes") or 0) / 1e9, ".2f") if ok and c.get("peak_allocated_bytes") else "-",
            pct("1%"), pct("2%"), pct("5%"), delta,
            _fmt(c.get("abs_rel"), ".4f") if ok else "-", _fmt(c.get("fusion_ms")) if ok else "-",
            _fmt(fl.get("compute_s", 0) * 1e3) if fl else "-", _fmt(fl.get("memory_s", 0) * 1e3) if fl else "-",
            _fmt(c.get("x_floor")) if ok else "-", c["status"] if not ok else "ok",
        ]) + " |")
    staged = [c for c in rows if c["status"] == "ok" and c.get("stages_ms")]
    if staged:
        out += ["", "Per-stage time of one profiled view (ms; summed kernel time on CUDA, CPU time otherwise; "
                "dnet includes sampling):", "",
                "| resolution | ops | dtype | " + " | ".join(STAGES) + " |", "|---|---|---|" + "---:|" * len(STAGES)]
        for c in staged:
            out.append(f"| {c['resolution']} | {c['backend']} | {c['dtype']} | "
                       + " | ".join(_fmt(c["stages_ms"][s]) for s in STAGES) + " |")
    if results["levers"]:
        out += ["", "Levers (largest resolution, ops auto, bfloat16; the main table's rows use the defaults: "
                "cudnn.benchmark on, channels-last on CUDA, source chunk by image size):", "",
                "| cudnn.benchmark | channels_last | source chunk | ms / view | peak alloc GB | <1 % | status |",
                "|---|---|---:|---:|---:|---:|---|"]
        for c in results["levers"]:
            ok = c["status"] == "ok"
            lv = c.get("levers") or c
            out.append(f"| {lv.get('cudnn_benchmark', '-')} | {lv.get('channels_last', '-')} | {lv.get('source_chunk', '-')} | "
                       f"{_fmt(c.get('view_ms')) if ok else '-'} | "
                       f"{_fmt((c.get('peak_allocated_bytes') or 0) / 1e9, '.2f') if ok and c.get('peak_allocated_bytes') else '-'} | "
                       f"{_fmt(100 * c['under']['1%'], '.2f') if ok and c['under']['1%'] is not None else '-'} | "
                       f"{c['status']} |")
    failed = [c for c in rows + results["levers"] if c["status"] not in ("ok",) and c.get("error")]
    if failed:
        out += ["", "Errors:", ""]
        for c in failed:
            what = (f"{c['resolution']} {c['requested_backend']} {c['dtype']}" if "resolution" in c
                    else f"lever {c.get('levers') or {k: c.get(k) for k in ('cudnn_benchmark', 'channels_last', 'source_chunk')}}")
            out.append(f"- {what}: {c['status']}: {c['error']}")
    out += ["", "Floor: FLOP floor = FLOPs / measured matmul rate (bf16; TF32 for float32 when cuDNN may use TF32); "
            "byte floor = per-layer minimum bytes / measured copy rate; × floor = measured / max(FLOP, byte floor)."]
    return "\n".join(out)


def _run_one(cfg: BenchConfig, scene, model, floor_fn) -> dict:
    """One configuration, with OOM and errors recorded instead of raised."""
    try:
        report = run_bench(cfg, scene=scene, model=model, log=log)
        return _summary(report, floor_fn(cfg))
    except torch.cuda.OutOfMemoryError as exc:
        return {"status": "OOM", "error": str(exc).splitlines()[0][:300]}
    except Exception as exc:  # noqa: BLE001 - record and go on with the sweep
        return {"status": f"error: {type(exc).__name__}", "error": str(exc).splitlines()[0][:300] if str(exc) else ""}


@click.command()
@click.option("--device", default="auto", show_default=True, help="auto, cuda, cuda:N or cpu.")
@click.option("--quick", is_flag=True, help=f"Only {', '.join(f'{w}x{h}' for w, h in QUICK_RESOLUTIONS)}, 2 timed views each.")
@click.option("--resolutions", default=None, help="Comma-separated WxH list instead of the paper's four.")
@click.option("--max-minutes", type=float, default=8.0, show_default=True,
              help="Time budget; configurations that would not finish in it are skipped.")
@click.option("--repeats", type=int, default=None, help="Timed views per configuration (default 3, quick 2).")
@click.option("--warmup", type=int, default=1, show_default=True, help="Untimed views per configuration.")
@click.option("--sources", type=int, default=4, show_default=True)
@click.option("--iters", type=int, default=9, show_default=True)
@click.option("--weights", default=None, help="Checkpoint (default: the shipped weights, random init if absent).")
@click.option("--levers/--no-levers", default=True, show_default=True, help="Measure cudnn.benchmark x channels_last.")
@click.option("--compile/--no-compile", "compile_nets", default=False, show_default=True,
              help="torch.compile the networks for every row (compilation stays for the process, so all or none).")
@click.option("--out", "out_dir", default=str(Path(__file__).resolve().parent / "results"), show_default=True,
              help="Folder of the JSON results.")
def main(device, quick, resolutions, max_minutes, repeats, warmup, sources, iters, weights, levers, compile_nets, out_dir):
    """Sweep ops x dtype x resolution for the depth estimation and compare with the card's floor."""
    t_start = time.perf_counter()
    budget = max_minutes * 60.0
    try:
        dev = resolve_device(device)
        res_list = ([parse_resolution(r) for r in resolutions.split(",")] if resolutions
                    else list(QUICK_RESOLUTIONS if quick else RESOLUTIONS))
    except IbmvsError as exc:
        raise click.UsageError(str(exc)) from None
    repeats = repeats or (2 if quick else 3)
    views = max(repeats + warmup + 2, sources + 2)
    model, weights_info, warnings = load_bench_model(weights, dev)
    for w in warnings:
        log(w)
    info = device_info(dev)
    date = datetime.date.today().isoformat()
    out_path = Path(out_dir) / f"{_slug(info.get('name') or dev.type)}_{date}{'_quick' if quick else ''}.json"
    out_path.parent.mkdir(parents=True, exist_ok=True)
    results = {"date": date, "device": info, "sources": sources, "iters": iters, "repeats": repeats, "warmup": warmup,
               "views": views, "weights": "random init" if weights_info["random_init"] else weights_info["path"],
               "warnings": list(warnings), "rates": None, "work": None, "configs": [], "levers": []}

    def save():
        results["elapsed_s"] = time.perf_counter() - t_start
        out_path.write_text(strict_json.dumps(results, indent=1))

    log(f"measuring the card: matmul and copy rates on {dev}")
    try:
        results["rates"] = measure_device_rates(dev, n=8192 if dev.type == "cuda" else 1024,
                                                copy_bytes=(1 << 30) if dev.type == "cuda" else (1 << 26))
    except Exception as exc:  # noqa: BLE001
        results["warnings"].append(f"rates not measured: {type(exc).__name__}: {exc}")
    log("counting FLOPs and bytes of a view at a proxy size")
    try:
        results["work"] = count_view_work(model, sources, iters, (256, 192) if dev.type == "cuda" else (64, 48), dev)
    except Exception as exc:  # noqa: BLE001
        results["warnings"].append(f"work not counted: {type(exc).__name__}: {exc}")
    release_memory(dev)
    save()

    def floor_fn(cfg):
        if not results["rates"] or not results["work"]:
            return None
        return view_floor(results["work"], cfg.resolution, cfg.dtype, results["rates"])

    ext_problem = _ext_status()
    if ext_problem:
        results["warnings"].append(f"ext rows skipped: {ext_problem}")
        log(f"note: {ext_problem}")
    durations: dict[tuple[str, str], tuple[int, float]] = {}  # path -> (pixels, seconds) of its last run
    first_scene = None
    for res in res_list:
        W, H = res
        base = BenchConfig(resolution=res, sources=sources, iters=iters, device=str(dev), warmup=warmup,
                           repeats=repeats, views=views, weights=weights, compile=compile_nets)
        elapsed = time.perf_counter() - t_start
        if elapsed > budget:
            for backend, dtype in PATHS:
                results["configs"].append({"resolution": f"{W}x{H}", "requested_backend": backend, "dtype": dtype,
                                           "status": "skipped: time budget"})
            continue
        try:
            scene = prepare_scene(base, dev, log)
        except Exception as exc:  # noqa: BLE001
            for backend, dtype in PATHS:
                results["configs"].append({"resolution": f"{W}x{H}", "requested_backend": backend, "dtype": dtype,
                                           "status": f"error: scene ({type(exc).__name__})", "error": str(exc)[:300]})
            save()
            continue
        finally:
            release_memory(dev)
        if first_scene is None:
            first_scene = (res, scene)
        for backend, dtype in PATHS:
            row = {"resolution": f"{W}x{H}", "requested_backend": backend, "dtype": dtype}
            elapsed = time.perf_counter() - t_start
            prev = durations.get((backend, dtype))
            estimate = prev[1] * (W * H) / prev[0] if prev else 0.0
            if backend == "ext" and ext_problem:
                row.update(status="skipped: extension unavailable")
            elif elapsed + estimate > budget:
                row.update(status=f"skipped: time budget ({elapsed / 60:.1f} of {max_minutes:g} min used, "
                                  f"this one needs ~{estimate / 60:.1f})")
            else:
                log(f"[{elapsed / 60:.1f} min] {W}x{H} {backend} {dtype}")
                t0 = time.perf_counter()
                row.update(_run_one(BenchConfig(**{**base.__dict__, "backend": backend, "dtype": dtype}), scene, model,
                                    floor_fn))
                release_memory(dev)  # after the exception (if any) and its frames are gone
                durations[(backend, dtype)] = (W * H, time.perf_counter() - t0)
            results["configs"].append(row)
            save()
        del scene
    if levers and first_scene is not None:
        res, scene = first_scene
        W, H = res
        for lever in LEVERS:
            row = dict(lever)
            elapsed = time.perf_counter() - t_start
            prev = durations.get(("ext" if not ext_problem else "torch", "bfloat16"))
            estimate = prev[1] * (W * H) / prev[0] if prev else 0.0
            if elapsed + estimate > budget:
                row.update(status="skipped: time budget")
            else:
                log(f"[{elapsed / 60:.1f} min] lever {lever}")
                cfg = BenchConfig(resolution=res, sources=sources, iters=iters, device=str(dev), warmup=warmup,
                                  repeats=repeats, views=views, weights=weights, backend="auto", dtype="bfloat16",
                                  fusion=False, profile=False, compile=compile_nets, **lever)
                row.update(_run_one(cfg, scene, model, floor_fn))
                release_memory(dev)
            row.pop("report", None)
            results["levers"].append(row)
            save()
    save()
    click.echo(markdown(results))
    log(f"results: {out_path} ({(time.perf_counter() - t_start) / 60:.1f} min)")


if __name__ == "__main__":
    main()
