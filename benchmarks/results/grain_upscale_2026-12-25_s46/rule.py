"""The pre-set rule of the grain lease (written 2026-12-25 before any grain run existed): the highest
mean of object and room under 1 % over the 72 validation scenes per kind (seeds 500-531 and 532-571,
640x480, S = 4, T = 8, W-Net fusion, --coarse-start 2:2), the shipped weights (275b15b9, recorded
as carry/mA_fp16.pt in the last lease) among the candidates: a candidate ships only if it beats them.
The motorcycle is reported and decides nothing. Args: jsonl files (32-scene ones named *v32*/*val32*,
40-scene ones otherwise). Prints the winner on stdout, the table on stderr."""
import json, sys
REC = "benchmarks/results/stage3_lr_2026-12-25_s45/"
files = [(REC + "call3_val32_mA.jsonl", 32), (REC + "call3_val40_mA.jsonl", 40)]
files += [(p, 32 if ("v32" in p or "val32" in p) else 40) for p in sys.argv[1:]]
rows, seen = {}, {}
for path, n in files:
    try:
        lines = open(path).read().splitlines()
    except OSError:
        continue
    for line in lines:
        if not line.startswith("{"):
            continue
        r = json.loads(line)
        c = "shipped (275b15b9)" if r["checkpoint"] == "carry/mA_fp16.pt" else r["checkpoint"]
        acc = rows.setdefault(c, {"object": 0.0, "room": 0.0})
        seen.setdefault(c, set()).add(n)
        for k in ("object", "room"):
            acc[k] += r[k]["under_1"] * n / 72
score = {c: (a["object"] + a["room"]) / 2 for c, a in rows.items() if seen[c] == {32, 40}}
for c, a in rows.items():
    print(c, sorted(seen[c]), round(100 * a["object"], 2), round(100 * a["room"], 2),
          round(100 * score[c], 2) if c in score else "incomplete", file=sys.stderr)
print(max(score, key=score.get))
