"""Closed-loop parameter sweep: the same scenarios under several settings, side by side.

    python benchmarks/sweep_closed_loop.py --seeds 200-209 --jacobian estimated,model \
        --variant '{}' --variant '{"control": {"backlash_share": 0.7}}' \
        --variant '{"edge_offset_px": 0.3}'

Each ``--variant`` is a JSON object of ``SimConfig`` fields to override; a nested
``"control"``, ``"monitor"`` or ``"gate"`` object overrides ``ControlConfig``, ``MonitorConfig`` or
``GateConfig`` fields. Scenarios are those of
``lasersteer bench`` (seed s, 3 + (s - 100) mod 3 regions), planned on the true regions
(the controller alone) unless a variant sets ``"regions_from": "detection"``. Prints mean and standard error over the seeds. This is how the
closed loop's settings were chosen: on seeds 200-209, then reported on the bench's 100-109.
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import git_rev, machine, table, with_variant  # noqa: E402

from lasersteer.sim.loop import SimConfig, simulate  # noqa: E402

KEYS = [("mean error µm", "mean_error_um"), ("cover %", "coverage_pct"), ("collateral %", "collateral_pct"),
        ("time s", "procedure_time_s"), ("dose within ±25 %, %", "dose_uniform_pct")]
TOTALS = [("frames outside", "surgical_frames_outside_allowed"), ("fault events", "fault_events")]


def _config(seed: int, jacobian: str, variant: dict) -> SimConfig:
    return with_variant(SimConfig(seed=seed, n_regions=3 + (seed - 100) % 3, jacobian=jacobian,
                                  regions_from="truth"), variant)


def _run(args) -> dict:
    seed, jacobian, variant = args
    return simulate(_config(seed, jacobian, variant)).metrics


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="200-209", help="a range A-B or a list a,b,c")
    ap.add_argument("--jacobian", default="estimated,model")
    ap.add_argument("--variant", action="append", default=None, help="JSON overrides (repeatable)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    seeds = _seeds(args.seeds)
    variants = [json.loads(v) for v in (args.variant or ["{}"])]
    print(f"machine: {machine()}, git {git_rev()}, seeds {args.seeds}, regions from truth\n")
    rows = []
    with ProcessPoolExecutor(args.workers) as pool:
        for v in variants:
            for jac in args.jacobian.split(","):
                ms = list(pool.map(_run, [(s, jac, v) for s in seeds]))
                cells = []
                for _, key in KEYS:
                    x = np.array([m[key] for m in ms], float)
                    cells.append(f"{x.mean():.2f} ± {x.std(ddof=1) / np.sqrt(len(x)):.2f}" if len(x) > 1
                                 else f"{x.mean():.2f}")
                cells.append(f"{min(m['coverage_pct'] for m in ms):.2f}")
                cells += [str(int(sum(m[key] for m in ms))) for _, key in TOTALS]
                rows.append([json.dumps(v) if v else "defaults", jac] + cells +
                            [f"{sum(m['completed'] for m in ms)}/{len(ms)}"])
                print(f"  {rows[-1]}", file=sys.stderr, flush=True)
    print(table(["variant", "Jacobian"] + [k for k, _ in KEYS] + ["worst cover %"] + [k for k, _ in TOTALS]
                + ["completed"], rows))


if __name__ == "__main__":
    main()
