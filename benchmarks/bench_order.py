"""Ordering benchmark (paper §II-C): solve time vs n, and optimality gaps.

    python benchmarks/bench_order.py [--quick] [--ortools-s 10]

Instances are realistic: region centres uniform in a square whose side grows
with sqrt(n) (constant density), the two nodes of a region 10-60 px apart.
Costs are the paper's eq. 6 (open path through all nodes).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402

from lasersteer.planning.ordering import solve_order  # noqa: E402


def instance(rng: np.random.Generator, n: int):
    side = 150.0 * np.sqrt(n)
    c = rng.uniform(0, side, (n, 2))
    ang = rng.uniform(0, np.pi, n)
    half = rng.uniform(5, 30, n)[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    return rng.uniform(0, side, 2), np.stack([c - half, c + half], axis=1)


def timed(start, nodes, method, **kw):
    t = time.perf_counter()
    r = solve_order(start, nodes, method, **kw)
    return r, time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer trials, n up to 200 only")
    ap.add_argument("--ortools-s", type=float, default=10.0, help="OR-Tools time limit per instance")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    print(f"machine: {machine()}\n")

    rows = []
    trials = 3 if args.quick else 10
    for n in range(3, 13):
        ts_e, ts_h, gaps, ts_b = [], [], [], []
        for _ in range(trials):
            start, nodes = instance(rng, n)
            e, te = timed(start, nodes, "exact")
            h, th = timed(start, nodes, "heuristic")
            ts_e.append(te)
            ts_h.append(th)
            gaps.append(100 * (h.cost_px / e.cost_px - 1))
            if n <= 7:
                b, tb = timed(start, nodes, "brute")
                assert abs(b.cost_px - e.cost_px) < 1e-6
                ts_b.append(tb)
        rows.append([n, f"{1e3 * np.median(ts_b):.1f}" if ts_b else "-", f"{1e3 * np.median(ts_e):.1f}",
                     f"{1e3 * np.median(ts_h):.1f}", f"{np.mean(gaps):.2f}", f"{np.max(gaps):.2f}"])
    print(f"Exact vs brute vs heuristic, {trials} random instances per n (median ms; gap = heuristic over exact)\n")
    print(table(["n", "brute ms", "exact ms", "heuristic ms", "mean gap %", "max gap %"], rows))

    try:
        import ortools  # noqa: F401
        have_ortools = True
    except ImportError:
        have_ortools = False
    rows = []
    sizes = [50, 200] if args.quick else [50, 200, 1000]
    for n in sizes:
        start, nodes = instance(rng, n)
        h, th = timed(start, nodes, "heuristic")
        row = [n, f"{th:.2f}", f"{h.cost_px:.0f}"]
        if have_ortools:
            o, to = timed(start, nodes, "ortools", time_limit_s=args.ortools_s)
            row += [f"{to:.1f}", f"{o.cost_px:.0f}", f"{h.cost_px / o.cost_px:.4f}"]
        else:
            row += ["-", "-", "-"]
        rows.append(row)
    print(f"\nAt scale: heuristic vs OR-Tools (GTSP routing model, guided local search, {args.ortools_s:g} s)\n")
    print(table(["n", "heuristic s", "heuristic cost px", "OR-Tools s", "OR-Tools cost px",
                 "cost ratio ours / OR-Tools"], rows))


if __name__ == "__main__":
    main()
