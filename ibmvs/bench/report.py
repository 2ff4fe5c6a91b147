"""The readable table of a benchmark report."""
from __future__ import annotations

import math

from ibmvs.bench.profiling import STAGES
from ibmvs.model.coarse_start import format_coarse_start, format_fine_end


def _fmt(x, spec=".1f", unit="") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return format(x, spec) + unit


def _gb(x) -> str:
    return "-" if x is None else f"{x / 1e9:.2f} GB"


def format_report(report: dict) -> str:
    """A readable multi-line table of a :func:`run_bench` report."""
    c, d, tm, mem, acc = report["config"], report["device"], report["time"], report["memory"], report["accuracy"]
    lines = [w for w in report["warnings"]]
    lines += [
        f"ibmvs bench  {c['resolution'][0]}x{c['resolution'][1]}  S={c['sources']}  T={c['iters']}"
        + (f" coarse-start={format_coarse_start(c['coarse_start'])}" if c.get("coarse_start") else "")
        + (f" fine-end={format_fine_end(c['fine_end'])}" if c.get("fine_end") else "")
        + f"  {report['dtype']}  "
        f"backend={report['backend']}  device={d['device']} ({d.get('name', '')})",
        f"scene        {report['scene']['kind']}, {report['scene']['views']} views, seed {report['scene']['seed']}, "
        f"timed views {report['scene']['timed_views']}",
        "levers       " + ", ".join(f"{k} {v}" for k, v in report.get("levers", {}).items())
        + (f"; graphs captured {report['cuda_graphs']['captures']}, replayed {report['cuda_graphs']['replays']}"
           if report.get("cuda_graphs") else ""),
        "",
        f"time / view  {_fmt(tm['view_ms'])} ms median ({tm['timer']}; all: "
        f"{', '.join(_fmt(x) for x in tm['view_ms_all'])})",
        f"peak memory  {_gb(mem['peak_allocated_bytes'])} allocated, {_gb(mem['peak_reserved_bytes'])} reserved, "
        f"{_gb(mem['resident_bytes'])} resident at start" if mem["peak_allocated_bytes"] is not None
        else f"peak memory  - (CPU; process peak RSS {_gb(mem['host_max_rss_bytes'])})",
    ]
    fu = report["fusion"]
    lines.append(f"fusion       {_fmt(fu['ms'])} ms for {fu['views']} views, {fu['points']} points" if fu else "fusion       -")
    under = acc["under"]
    lines.append(f"accuracy     under 1/2/5 %: {_fmt(100 * under['1%'], '.2f')} / {_fmt(100 * under['2%'], '.2f')} / "
                 f"{_fmt(100 * under['5%'], '.2f')} %   abs_rel {_fmt(acc['abs_rel'], '.4f')}   "
                 f"({acc['num_valid']} GT pixels)")
    st = report["stages"]
    if st:
        lines += ["", f"{'stage':<10}{'calls':>7}{'device ms':>12}{'cpu ms':>12}"]
        for name in (*STAGES, "view"):
            s = st[name]
            lines.append(f"{name:<10}{s['calls']:>7}{_fmt(s['device_ms']):>12}{_fmt(s['cpu_ms']):>12}")
        lines.append("(dnet ranges include sampling; 'view' is the whole profiled view)")
    if report.get("top_kernels"):
        lines += ["", f"{'ms':>9}{'share':>7}{'calls':>7}  operator (self time)"]
        for k in report["top_kernels"]:
            lines.append(f"{k['ms']:>9.1f}{100 * k['share']:>6.1f}%{k['calls']:>7}  {k['name'][:100]}")
    return "\n".join(lines)
