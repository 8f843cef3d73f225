"""Success against the number of distractors, all four methods, Wilson 95 %
intervals, from the per-trial CSVs beside this script (two `asor eval
--clutter none,1,2,3 --trials 20 --seed 1` runs on the same scenes).
Usage: python3 plot.py OUT.png   (needs matplotlib)"""
import csv, math, os, sys
import matplotlib
matplotlib.use("Agg")
import matplotlib.pyplot as plt

here = os.path.dirname(os.path.abspath(__file__))
methods = ["no-attention", "tfa", "asor-ia", "asor-ea"]
conds = ["none", "1", "2", "3"]

def wilson(k, n, z=1.96):
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return c - h, c + h

fig, ax = plt.subplots(figsize=(7, 4))
for i, m in enumerate(methods):
    rows = list(csv.DictReader(open(os.path.join(here, m, "trials.csv"))))
    rates, lo, hi = [], [], []
    for c in conds:
        r = [t["success"] == "true" for t in rows if t["clutter"] == c]
        k, n = sum(r), len(r)
        a, b = wilson(k, n)
        rates.append(100 * k / n)
        lo.append(100 * (k / n - a))
        hi.append(100 * (b - k / n))
    x = [j + (i - 1.5) * 0.06 for j in range(len(conds))]
    ax.errorbar(x, rates, yerr=[lo, hi], marker="o", capsize=3, label=m)
ax.set_xticks(range(len(conds)), ["0", "1", "2", "3"])
ax.set_xlabel("distractors beside the target")
ax.set_ylabel("success (%), Wilson 95 %")
ax.set_ylim(0, 70)
ax.set_title("Table 1 checkpoints, 10 tasks x 20 trials a point, seed 1")
ax.legend()
fig.tight_layout()
fig.savefig(sys.argv[1], dpi=110)
print("wrote", sys.argv[1])
