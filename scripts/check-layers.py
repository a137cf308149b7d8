#!/usr/bin/env python3
"""Checks the architecture's two rules (docs/design.md, "Layers"); CI runs it before the tests.

1. Crates: the server's dependency graph holds no trainer, plotting or synthesis crate, and the trainer's no
   HTTP, gRPC or SQL crate (`cargo tree -e normal`, so dev-dependencies do not count).
2. Modules: within each crate, no import cycle between modules. An edge A -> B is a `crate::B` or
   `super::B` path in A's non-test code (comments stripped; grouped `crate::{B, C}` imports count); a
   module naming its own ancestor (a parent's items) is not an edge. Cycles are the strongly connected
   components of that graph.

Exit status 1 and the offending crates or cycles when a rule is broken.
"""
import os
import re
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CRATES = {"core": "cac-core", "train": "cac-train", "server": "cac-server"}
FORBIDDEN = {
    "cac-server": {"cac-train", "plotters", "indicatif", "rayon", "rand_distr"},
    "cac-train": {"cac-server", "axum", "tonic", "sqlx", "hyper", "tower-http"},
    "cac-core": {"cac-train", "cac-server", "axum", "tonic", "sqlx", "plotters", "indicatif", "rayon"},
}


def crate_deps(package):
    out = subprocess.run(
        ["cargo", "tree", "-p", package, "-e", "normal", "--prefix", "none", "--offline"],
        cwd=ROOT, capture_output=True, text=True,
    )
    if out.returncode != 0:
        out = subprocess.run(
            ["cargo", "tree", "-p", package, "-e", "normal", "--prefix", "none"],
            cwd=ROOT, capture_output=True, text=True, check=True,
        )
    return {line.split()[0] for line in out.stdout.splitlines() if line.strip()}


def modules(src):
    """Module path ('rl::algos::cql') -> file, for every .rs file under a crate's src/."""
    mods = {}
    for d, _, files in os.walk(src):
        for f in files:
            if not f.endswith(".rs"):
                continue
            path = os.path.join(d, f)
            parts = os.path.relpath(path, src)[:-3].split(os.sep)
            if parts[-1] in ("mod", "lib", "main"):
                parts = parts[:-1]
            mods["::".join(parts)] = path
    return mods


def code_of(path):
    """A file's code without its tests and comments."""
    text = open(path, encoding="utf-8").read()
    cut = text.find("#[cfg(test)]")
    if cut >= 0:
        text = text[:cut]
    return "\n".join(line.split("//")[0] for line in text.splitlines())


def resolve(mods, parts):
    for k in range(len(parts), 0, -1):
        cand = "::".join(parts[:k])
        if cand in mods:
            return cand
    return None


def graph(src):
    mods = modules(src)
    edges = {m: set() for m in mods}
    for m, path in mods.items():
        code = code_of(path)
        here = m.split("::") if m else []
        parent = here[:-1]
        refs = [("crate", r) for r in re.findall(r"\bcrate::([a-z_0-9:]+)", code)]
        refs += [("super", r) for r in re.findall(r"\bsuper::([a-z_0-9:]+)", code)]
        for base, prefix, group in re.findall(r"\b(crate|super)::((?:[a-z_0-9]+::)*)\{([^}]*)\}", code):
            refs += [(base, prefix + x.strip()) for x in group.split(",") if x.strip()]
        for base, ref in refs:
            parts = [p for p in ref.split("::") if p and p != "self"]
            if base == "super":
                parts = parent + parts
            target = resolve(mods, parts)
            if target is None or target == m or (m + "::").startswith(target + "::") or target == "":
                continue
            edges[m].add(target)
    return edges


def cycles(edges):
    index, low, stack, on, found, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(sorted(comp))

    sys.setrecursionlimit(10_000)
    for v in edges:
        if v not in index:
            visit(v)
    return found


def main():
    broken = False
    for package, forbidden in FORBIDDEN.items():
        bad = sorted(crate_deps(package) & forbidden)
        print(f"{package}: {'depends on ' + ', '.join(bad) if bad else 'no forbidden crate'}")
        broken |= bool(bad)
    for folder, package in CRATES.items():
        edges = graph(os.path.join(ROOT, "crates", folder, "src"))
        found = cycles(edges)
        n = sum(len(e) for e in edges.values())
        print(f"{package}: {len(edges)} modules, {n} import edges, "
              f"{'cycles: ' + str(found) if found else 'no import cycle'}")
        broken |= bool(found)
    sys.exit(1 if broken else 0)


if __name__ == "__main__":
    main()
