"""The pre-set rule: the highest mean of object and room under 1 % over the 72 validation scenes per kind
(seeds 500-531 and 532-571, 640x480, S = 4, T = 8, W-Net fusion, --coarse-start 2:2). Args: jsonl files
(32-scene ones first, named *v32*; 40-scene ones *v40*); the shipped weights' rows come from the last
lease's records. Prints the winner's checkpoint path (or 'shipped') on stdout, the table on stderr."""
import json, sys
REC = "benchmarks/results/stage3_640_2026-12-25_s44/"
files = [(REC + "call4_val32_new.jsonl", 32), (REC + "call4_val40_new.jsonl", 40)]
files += [(p, 32 if "v32" in p else 40) for p in sys.argv[1:]]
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
        c = "shipped" if r["checkpoint"] == "carry/m50_fp16.pt" else r["checkpoint"]
        acc = rows.setdefault(c, {"object": 0.0, "room": 0.0})
        seen.setdefault(c, set()).add(n)
        for k in ("object", "room"):
            acc[k] += r[k]["under_1"] * n / 72
score = {c: (a["object"] + a["room"]) / 2 for c, a in rows.items() if seen[c] == {32, 40}}
for c, a in rows.items():
    print(c, sorted(seen[c]), round(100 * a["object"], 2), round(100 * a["room"], 2),
          round(100 * score[c], 2) if c in score else "incomplete", file=sys.stderr)
print(max(score, key=score.get))
