#!/usr/bin/env python3
"""Flat DAgger against flat BC, seed by seed, from `hilt experiment maze` CSVs.

    python3 results/maze-s14/paired.py A/maze.csv B/maze.csv ...

Per episode count: the seeds both methods reached, each method's mean success (and mean
per-step accuracy on the teacher's test paths), the mean of the paired difference
(flat DAgger − flat BC, same seed) with a 95% t interval, and on how many seeds flat DAgger
is ahead. Rows of the same (method, seed, episodes) in two files: the last file wins.
Standard library only.
"""

import csv
import math
import sys
from collections import defaultdict

# Two-sided 95% critical values of Student's t, by degrees of freedom.
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306,
       9: 2.262, 10: 2.228, 11: 2.201, 12: 2.179, 14: 2.145, 19: 2.093, 29: 2.045}


def t95(df):
    return T95.get(df) or T95[max(k for k in T95 if k <= df)]


def main(paths):
    rows = {}
    for p in paths:
        with open(p) as f:
            for r in csv.DictReader(f):
                rows[(r["method"], int(r["seed"]), int(r["episodes"]))] = r
    by_count = defaultdict(dict)
    for (method, seed, episodes), r in rows.items():
        by_count[episodes].setdefault(seed, {})[method] = r
    print("episodes | seeds | flat BC | flat DAgger | DAgger − BC [95% CI] | DAgger ahead | labels BC / DAgger")
    for episodes in sorted(by_count):
        pairs = [m for m in by_count[episodes].values() if {"flat-bc", "flat-dagger"} <= m.keys()]
        if not pairs:
            continue
        n = len(pairs)

        def mean(method, field):
            return sum(float(m[method][field]) for m in pairs) / n

        d = [float(m["flat-dagger"]["success"]) - float(m["flat-bc"]["success"]) for m in pairs]
        dm = sum(d) / n
        if n > 1:
            sd = math.sqrt(sum((x - dm) ** 2 for x in d) / (n - 1))
            half = t95(n - 1) * sd / math.sqrt(n)
            ci = f"[{dm - half:+.3f}, {dm + half:+.3f}]"
        else:
            ci = "–"
        ahead = sum(x > 0 for x in d)
        level = sum(x == 0 for x in d)
        print(
            f"{episodes} | {n} | {mean('flat-bc', 'success'):.3f} ({mean('flat-bc', 'per_step_accuracy'):.3f})"
            f" | {mean('flat-dagger', 'success'):.3f} ({mean('flat-dagger', 'per_step_accuracy'):.3f})"
            f" | {dm:+.3f} {ci} | {ahead} of {n}" + (f" ({level} level)" if level else "")
            + f" | {mean('flat-bc', 'labels'):.0f} / {mean('flat-dagger', 'labels'):.0f}"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
