#!/usr/bin/env python3
"""Off-policy estimates from a served fleet's log, scored against the truth through the same server
(docs/results/ope.md, "From a served fleet's log").

Inputs are `scripts/closed-loop.sh` output folders (each with decisions.jsonl and outcomes.jsonl): one where the
behaviour drove, and one per candidate where that candidate drove the same world on the same seeds. Each export
is split into GROUPS logs of consecutive runs (a closed loop places its runs a day apart on the driven clock, in
the order seeds x windows), so log g of the behaviour and of each candidate hold the same runs. Per log,
`cac-train ope --log` estimates every candidate from the behaviour's log; the candidate's truth is the mean of its
own log's seeks read the same way (the "behaviour (the log's own mean)" row of `ope --log` on its log).

  scripts/closed-loop-ope.py --data runs/repro/data --behaviour runs/closed-loop-ope \\
      --candidate runs/repro/models/sac/seed-1=runs/closed-loop-ope-sac \\
      --candidate runs/repro/models/cac/seed-2=runs/closed-loop-ope-cac2 --groups 4 --out runs/closed-loop-ope/split
"""
import argparse
import json
import os
import subprocess

RUN_GAP_MS = 6 * 3600 * 1000
ESTIMATORS = ["IS", "WIS", "PDIS", "WPDIS", "DM", "DR", "WDR"]


def split(src, out, groups):
    """Writes d{g}.jsonl / o{g}.jsonl for each group of consecutive runs of the export in `src`."""
    rows = [json.loads(line) for line in open(os.path.join(src, "decisions.jsonl"))]
    outcomes = [json.loads(line) for line in open(os.path.join(src, "outcomes.jsonl"))]
    rows.sort(key=lambda r: r["decided_at_ms"])
    starts = [rows[0]["decided_at_ms"]]
    starts += [b["decided_at_ms"] for a, b in zip(rows, rows[1:]) if b["decided_at_ms"] - a["decided_at_ms"] > RUN_GAP_MS]
    per = len(starts) // groups
    assert per >= 1, f"{src}: {len(starts)} runs for {groups} groups"
    bounds = [starts[g * per] for g in range(groups)] + [float("inf")]
    os.makedirs(out, exist_ok=True)
    for g in range(groups):
        lo, hi = bounds[g], bounds[g + 1]
        with open(f"{out}/d{g}.jsonl", "w") as f:
            f.writelines(json.dumps(r) + "\n" for r in rows if lo <= r["decided_at_ms"] < hi)
        with open(f"{out}/o{g}.jsonl", "w") as f:
            f.writelines(json.dumps(o) + "\n" for o in outcomes if lo <= o["occurred_at_ms"] < hi)
    return len(starts), per


def ope(args, folder, g, candidates, rollouts, bootstrap):
    out = f"{folder}/r{g}"
    subprocess.run(
        [args.cac_train, "ope", "--data", args.data, "--log", f"{folder}/d{g}.jsonl", "--outcomes",
         f"{folder}/o{g}.jsonl", "--candidate", *candidates, "--rollouts", str(rollouts), "--bootstrap",
         str(bootstrap), "--out", out],
        check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return json.load(open(f"{out}/ope.json"))["rows"]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--data", required=True)
    p.add_argument("--behaviour", required=True)
    p.add_argument("--candidate", action="append", required=True, help="MODEL=LOOP_DIR")
    p.add_argument("--groups", type=int, default=4)
    p.add_argument("--out", required=True)
    p.add_argument("--cac-train", default="target/release/cac-train")
    args = p.parse_args()
    cands = dict(c.split("=", 1) for c in args.candidate)
    folders = {"behaviour": (args.behaviour, f"{args.out}/behaviour")}
    for i, (model, loop) in enumerate(cands.items()):
        folders[model] = (loop, f"{args.out}/candidate-{i}")
    for name, (src, dst) in folders.items():
        runs, per = split(src, dst, args.groups)
        print(f"{name}: {runs} runs, {per} per log")
    scored = {m: {e: [] for e in ESTIMATORS} for m in cands}
    for g in range(args.groups):
        rows = ope(args, folders["behaviour"][1], g, list(cands), 8, 400)
        for model in cands:
            truth = ope(args, folders[model][1], g, ["heuristic"], 2, 50)[-1]["seek_minutes"]
            row = next(r for r in rows if r["name"] == model)
            for e, v in row["estimates"]["by"]:
                scored[model][e].append((v["estimate"], v["low"], v["high"], truth))
        print(f"log {g}: behaviour {rows[-1]['seek_minutes']:.2f} min over {rows[-1]['seeks']} seeks; truths "
              + ", ".join(f"{m} {scored[m]['DR'][-1][3]:.2f}" for m in cands))
    print("\n| Candidate | truth, mean over logs (min) | " + " | ".join(ESTIMATORS) + " |")
    print("|---|---|" + "---|" * len(ESTIMATORS))
    for m in cands:
        cells = []
        for e in ESTIMATORS:
            xs = scored[m][e]
            mean = sum(x[0] for x in xs) / len(xs)
            err = sum(abs(x[0] - x[3]) / x[3] for x in xs) / len(xs)
            cover = sum(x[1] <= x[3] <= x[2] for x in xs)
            cells.append(f"{mean:.1f} ({100 * err:.0f} %, {cover}/{len(xs)})")
        truth = sum(x[3] for x in scored[m]["DR"]) / args.groups
        print(f"| {m} | {truth:.2f} | " + " | ".join(cells) + " |")
    models = list(cands)
    if len(models) == 2:
        for e in ESTIMATORS:
            a, b = scored[models[0]][e], scored[models[1]][e]
            right = sum((x[0] < y[0]) == (x[3] < y[3]) for x, y in zip(a, b))
            print(f"{e} ranks the two as their truths do in {right} of {args.groups} logs")


if __name__ == "__main__":
    main()
