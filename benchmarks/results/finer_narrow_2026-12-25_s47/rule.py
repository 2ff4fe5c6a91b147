"""The pre-set rule of this lease (written 2026-12-25 12:30 UTC, candidates renamed 12:50, before any run existed).

Candidates: F1, FN (stage 3 from the shipped weights, seed 77, with --finer 0.5 / --finer 0.5 --narrow 0.5) and
their equal means with the shipped weights, mF1, mFN. A candidate is eligible only if
  (a) its motorcycle share under 1 % (CPU, x1, --coarse-start 2:2, T = 8, S = 1; carry/s47/cpu_moto.txt, which
      also scores the shipped weights in the same run) is at least the shipped weights' + 2.0 points, and
  (b) its mean of object and room under 1 % over the 72 validation scenes per kind (seeds 500-531 and 532-571,
      640x480, S = 4, T = 8, W-Net fusion, --coarse-start 2:2; GPU) is at least the shipped weights' 63.70 - 0.3.
Among the eligible the highest (b) ships; with none eligible the shipped weights stay.
Args: the validation jsonl files (32-scene ones named *v32*), then the motorcycle text file last."""
import json, re, sys
REC = "benchmarks/results/stage3_lr_2026-12-25_s45/"
files = [(REC + "call3_val32_mA.jsonl", 32), (REC + "call3_val40_mA.jsonl", 40)]
files += [(p, 32 if "v32" in p else 40) for p in sys.argv[1:-1]]
name = lambda c: "shipped" if c.endswith("mA_fp16.pt") or c.endswith("ibmvs_default.pt") else c.rsplit("/", 1)[-1].split("_")[0]
rows, seen = {}, {}
for path, n in files:
    for line in open(path).read().splitlines():
        if line.startswith("{"):
            r = json.loads(line)
            acc = rows.setdefault(name(r["checkpoint"]), {"object": 0.0, "room": 0.0})
            seen.setdefault(name(r["checkpoint"]), set()).add(n)
            for k in ("object", "room"):
                acc[k] += 100 * r[k]["under_1"] * n / 72
moto = {}
for line in open(sys.argv[-1]):
    m = re.match(r"(\S+) .*2:2 ([0-9.]+)/", line)
    if m:
        moto[name(m.group(1))] = float(m.group(2))
syn = {c: (a["object"] + a["room"]) / 2 for c, a in rows.items() if seen[c] == {32, 40}}
best, best_syn = "shipped", None
for c in sorted(syn):
    ok = c != "shipped" and c in moto and moto[c] >= moto["shipped"] + 2.0 and syn[c] >= syn["shipped"] - 0.3
    print(f"{c}: object {rows[c]['object']:.2f} room {rows[c]['room']:.2f} mean {syn[c]:.2f} motorcycle {moto.get(c, float('nan')):.1f}"
          f" {'eligible' if ok else ''}", file=sys.stderr)
    if ok and (best_syn is None or syn[c] > best_syn):
        best, best_syn = c, syn[c]
print(best)
