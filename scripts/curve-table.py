#!/usr/bin/env python3
"""A sweep's validation learning curves as the Markdown tables of docs/results/curves.md.

Usage: scripts/curve-table.py SWEEP_OUT [LABEL ...]

Reads SWEEP_OUT/sweep.json (`cac-train sweep --out SWEEP_OUT`) and each candidate's training.csv, and prints one
table per candidate (with several training seeds, their means and the spread of the seeds' mean ratios):
every scored checkpoint's mixed-world ratios (robotaxi seek over the humans' beside them)
at the sweep's shares and their mean, the DataEnv's seek and mean fare, and the critics' mean Q and CQL gap of
the batch logged at that step.
"""
import csv
import json
import sys
from pathlib import Path


def training_log(path):
    rows = {}
    with open(path) as f:
        for r in csv.DictReader(f):
            rows[int(r["step"])] = r
    return rows


def main():
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    out = Path(sys.argv[1])
    only = set(sys.argv[2:])
    sweep = json.loads((out / "sweep.json").read_text())
    shares = [f"{round(s * 100)} %" for s in sweep["shares"]]
    by_label = {}
    for scored in sweep["scored"]:
        by_label.setdefault(scored["label"], []).append(scored)
    for label, points in by_label.items():
        if only and label not in only:
            continue
        seeds = sweep.get("seeds", [sweep.get("seed", 1)])
        folders = [out / "models" / label] if len(seeds) == 1 else \
            [out / "models" / label / f"seed-{s}" for s in seeds]
        logs = [training_log(f / "training.csv") for f in folders]
        several = len(seeds) > 1
        print(f"**{label}** (`{points[0]['flags']}`{f', training seeds {seeds}' if several else ''}):\n")
        print("| steps | " + " | ".join(shares) + " | mean" + (" | sd over seeds" if several else "")
              + " | DataEnv seek (min) | DataEnv mean fare (Yuan) | critics' mean Q | CQL gap |")
        print("|---" * (len(shares) + 6 + several) + "|")
        for p in sorted(points, key=lambda p: p["step"]):
            ratios = p["mixed_ratios"]
            env = p["validation"]["mean"]
            at = [log[p["step"]] for log in logs if p["step"] in log]
            q = sum(float(a["mean_q"]) for a in at) / len(at) if at else float("nan")
            gap = sum(float(a["conservative"]) for a in at) / len(at) if at else float("nan")
            cells = " | ".join(f"{r:.3f}" for r in ratios)
            spread = ""
            if several:
                means = [sum(r) / len(r) for r in p["seed_ratios"]]
                centre = sum(means) / len(means)
                spread = f" | {(sum((m - centre) ** 2 for m in means) / len(means)) ** 0.5:.3f}"
            print(f"| {p['step'] // 1000}k | {cells} | {sum(ratios) / len(ratios):.3f}{spread} | "
                  f"{env['avg_seek_minutes']:.2f} | {env['mean_fare']:.2f} | {q:.1f} | {gap:.2f} |")
        print()


if __name__ == "__main__":
    main()
