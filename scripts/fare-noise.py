#!/usr/bin/env python3
"""How noisy a prepared data set's per-state fares are (docs/evaluation.md, "where the learners' MDP is not the
world's").

Usage: scripts/fare-noise.py DATA

Reads DATA/goals-train.safetensors and DATA/goals-validation.safetensors (`cac-train prepare`'s goal tables:
per (cell, slot, weekday) state, its pickups and their mean fare) and prints, by how many train pickups a goal
state had, how many such states there are and their fares' mean and spread; then what the validation week paid
in the states whose single train fare was over 40 Yuan.
"""
import array
import json
import statistics
import struct
import sys
from pathlib import Path


def tensors(path):
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8:8 + n])
    out = {}
    for name, info in header.items():
        if name == "__metadata__":
            continue
        start, end = info["data_offsets"]
        values = array.array({"F32": "f", "I64": "q"}[info["dtype"]])
        values.frombytes(raw[8 + n + start:8 + n + end])
        out[name] = values
    return out


def main():
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    data = Path(sys.argv[1])
    train = tensors(data / "goals-train.safetensors")
    validation = tensors(data / "goals-validation.safetensors")
    state, count, fare = train["state"], train["count"], train["mean_fare"]
    print(f"train goal states {len(state)}, pickups {int(sum(count))}")
    for lo, hi in [(1, 1), (2, 3), (4, 10), (11, None)]:
        fares = [fare[i] for i in range(len(state)) if count[i] >= lo and (hi is None or count[i] <= hi)]
        span = f"{lo}" if lo == hi else (f"{lo}+" if hi is None else f"{lo}-{hi}")
        if fares:
            print(f"  {span} pickups: {len(fares)} states, fare mean {statistics.mean(fares):.2f} "
                  f"sd {statistics.pstdev(fares):.2f} max {max(fares):.1f}")
    later = dict(zip(validation["state"], validation["mean_fare"]))
    long_once = [i for i in range(len(state)) if count[i] == 1 and fare[i] > 40]
    paid = [later[state[i]] for i in long_once if state[i] in later]
    print(f"seen once with a fare over 40: {len(long_once)} states; {len(paid)} had validation pickups, "
          f"mean fare there {statistics.mean(paid):.2f}" if paid else "")


if __name__ == "__main__":
    main()
