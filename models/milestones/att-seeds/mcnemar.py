#!/usr/bin/env python3
"""Paired comparison of two `asor eval` per-trial files on the same scenes.

`mcnemar.py A.csv B.csv` prints, per clutter condition: successes of each,
the discordant counts (only A, only B) and McNemar's exact two-sided p (a
binomial test of only-A against only-A + only-B at 1/2), as `asor eval`'s
own paired table computes it. Scenes are matched by (task, clutter, trial,
seed); a scene missing from either file is an error.
"""
import csv
import sys
from math import comb


def load(path):
    rows = {}
    with open(path) as f:
        for r in csv.DictReader(f):
            rows[(r["task"], r["clutter"], r["trial"], r["seed"])] = r["success"] == "true"
    return rows


def exact(b, c):
    n = b + c
    if n == 0:
        return 1.0
    k = min(b, c)
    p = 2 * sum(comb(n, i) for i in range(k + 1)) / 2**n
    return min(1.0, p)


a, b = load(sys.argv[1]), load(sys.argv[2])
if a.keys() != b.keys():
    sys.exit("the two files do not hold the same scenes")
for clutter in sorted({k[1] for k in a}):
    keys = [k for k in a if k[1] == clutter]
    sa = sum(a[k] for k in keys)
    sb = sum(b[k] for k in keys)
    only_a = sum(a[k] and not b[k] for k in keys)
    only_b = sum(b[k] and not a[k] for k in keys)
    print(f"{clutter}: {sa}/{len(keys)} vs {sb}/{len(keys)}; only first {only_a}, only second {only_b}; McNemar exact p = {exact(only_a, only_b):.2g}")
