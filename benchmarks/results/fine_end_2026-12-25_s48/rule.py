"""The pre-set rule of this lease (written 2026-12-25 15:55 UTC, before any GPU run of the fine end).

Question: does `auto` get a fine end of 2:3 (the last three iterations on images magnified twice)?
Measured with the weights shipped now, --coarse-start 2:2, W-Net fusion, T = 8, S = 4, 640x480, the 72
validation scenes per kind (seeds 500-531 and 532-571), float32, GPU (call 1: the fine ends none and 2:3 in the
same run). 2:3 is adopted for the sizes where auto's coarse start is 2:2 (longest side 640-1024) only if
  (a) object under 1 % >= none's - 0.3 and room under 1 % >= none's - 0.3 (72 scenes each), and
  (b) the motorcycle under 1 % (CPU, x1, 2:2, T = 8; carry/s48/moto1.txt: none 63.5, 2:3 71.2) >= none's + 2, and
  (c) the Lund door's sparse points under 1 % (call 2: reconstruct on the GPU with its defaults, the fine ends none
      and 2:3 in the same call, benchmarks/sparse_depth_check.py) >= none's - 0.5.
(c) is read from the call-2 JSONs given as the last two arguments (none first); without them, (a) and (b) decide and
the answer says (c) is open. Args: the validation jsonl files of call 1, then optionally lund_none.json lund_2x3.json."""
import json, sys

MOTO = {"none": 63.5, "2:3": 71.2}
val = [a for a in sys.argv[1:] if a.endswith(".jsonl")]
lund = [a for a in sys.argv[1:] if a.endswith(".json")]
acc, n_of = {}, {}
for path in val:
    for line in open(path):
        if line.startswith("{"):
            r = json.loads(line)
            n = len(r["object"]["under_1_per_scene"])
            a = acc.setdefault(r["fine_end"], {"object": 0.0, "room": 0.0})
            n_of[r["fine_end"]] = n_of.get(r["fine_end"], 0) + n
            for k in ("object", "room"):
                a[k] += 100 * r[k]["under_1"] * n
assert set(n_of) == {"none", "2:3"} and n_of["none"] == n_of["2:3"] in (72, 6), n_of  # 6: the amendment's CPU path
for k, a in acc.items():
    for kind in a:
        a[kind] /= n_of[k]
base, fe = acc["none"], acc["2:3"]
ok_a = fe["object"] >= base["object"] - 0.3 and fe["room"] >= base["room"] - 0.3
ok_b = MOTO["2:3"] >= MOTO["none"] + 2
for k, a in acc.items():
    print(f"fine end {k}: object {a['object']:.2f} room {a['room']:.2f} mean {(a['object'] + a['room']) / 2:.2f}")
print(f"(a) {ok_a}  (b) {ok_b}")
if len(lund) == 2:
    u = [next(iter(json.load(open(p)).values()))["under_1"] for p in lund]  # sparse_depth_check.py: percent
    print("Lund under 1 %:", u)
    ok_c = u[1] >= u[0] - 0.5
    print(f"(c) {ok_c}")
    print("ADOPT 2:3" if ok_a and ok_b and ok_c else "KEEP none")
else:
    print("(c) open;", "(a) and (b) hold" if ok_a and ok_b else "KEEP none")

# Amendment, written 2026-12-25 16:22 UTC, before the CPU runs below had printed anything: four calls for a GPU
# (15:54-16:21 UTC) got no machine. If none comes, (a) is read from the CPU instead: the same settings
# (validate_weights.py, 640x480, 2:2, W-Net fusion, float32), 6 validation scenes per kind (seeds 500-505; one
# process per fine end, cpu_val6_none.jsonl and cpu_val6_2x3.jsonl), with the same tolerance of 0.3 point per kind,
# and (c) from the CPU run of reconstruct with its defaults (carry/s48/lund_fe23_cpu.json against the shipped
# weights' 93.56 % of the last lease, benchmarks/results/finer_narrow_2026-12-25_s47/lund_shipped.json, the same
# command without --fine-end). A decision made so says that it rests on 6 scenes per kind, not 72.
