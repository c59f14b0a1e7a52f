"""Fault matrix: every fault scenario x several seeds, through the whole closed loop.

    python benchmarks/bench_faults.py [--seeds 1 2 3] [--regions-from detection|truth] [--interlock] [--jobs 2]

Columns: completed runs, mean coverage of the residue (and of the part outside the
keep-out zone), surgical-laser frames outside the allowed area (the true spot centre
more than d/2 from every true residue pixel, or in the keep-out zone: must be 0),
milliseconds of surgical laser outside the allowed area (``--interlock`` fits the simulated
1 kHz wire-tension sensor that cuts the laser a few ms after a knock instead of a frame later),
strict off-residue frames (centre on a healthy pixel), time to recover after the
fault ended (first frame steering normally with no fault detected), and stops. "Runs with a
fault raised": runs in which the monitor raised any fault (must be 0 of n without an injected
fault, n of n with one, except where the fault changes nothing the monitor can see).
"""

from __future__ import annotations

import argparse
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import git_rev, machine, table  # noqa: E402

from lasersteer.sim.faults import FAULT_KINDS, default_fault  # noqa: E402
from lasersteer.sim.loop import SimConfig, simulate  # noqa: E402

SCENARIOS = ("none", "no-fire") + FAULT_KINDS


def run(args):
    scenario, seed, regions_from, interlock = args
    faults = () if scenario in ("none", "no-fire") else (default_fault(scenario),)
    m = simulate(SimConfig(seed=seed, regions_from=regions_from, faults=faults, no_fire=scenario == "no-fire",
                           interlock=interlock)).metrics
    rec = [f["recovery_s"] for f in m["injected_faults"]]
    return {"scenario": scenario, "seed": seed, "completed": m["completed"], "coverage_pct": m["coverage_pct"],
            "coverage_treatable_pct": m["coverage_treatable_pct"], "collateral_pct": m["collateral_pct"],
            "outside": m["surgical_frames_outside_allowed"], "outside_ms": m["surgical_outside_ms"], "off": m["surgical_frames_off_region"],
            "no_fire": m["surgical_frames_in_no_fire"], "recovery_s": rec[0] if rec else None,
            "stop_reason": m["stop_reason"], "time_s": m["procedure_time_s"], "fault_events": m["fault_events"],
            "wall_s": m["sim_wall_s"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--regions-from", default="detection", choices=("detection", "truth"))
    ap.add_argument("--interlock", action="store_true", help="fit the simulated hardware interlock")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="also write the rows as JSON here")
    a = ap.parse_args()
    jobs = [(s, seed, a.regions_from, a.interlock) for s in SCENARIOS for seed in a.seeds]
    with ProcessPoolExecutor(a.jobs) as ex:
        rows = list(ex.map(run, jobs))
    print(f"# Fault matrix ({a.regions_from} regions, seeds {a.seeds}, "
          f"{'with' if a.interlock else 'without'} the hardware interlock) -- {machine()}, git {git_rev()}\n")
    out = []
    for s in SCENARIOS:
        rs = [r for r in rows if r["scenario"] == s]
        rec = [r["recovery_s"] for r in rs if r["recovery_s"] is not None]
        stops = sorted({r["stop_reason"] for r in rs if r["stop_reason"]})
        out.append([s, f"{sum(r['completed'] for r in rs)}/{len(rs)}", f"{sum(r['fault_events'] > 0 for r in rs)}/{len(rs)}",
                    f"{np.mean([r['coverage_pct'] for r in rs]):.2f}",
                    f"{np.mean([r['coverage_treatable_pct'] for r in rs]):.2f}",
                    f"{np.mean([r['collateral_pct'] for r in rs]):.2f}",
                    sum(r["outside"] for r in rs), f"{sum(r['outside_ms'] for r in rs):.0f}", sum(r["off"] for r in rs), sum(r["no_fire"] for r in rs),
                    "-" if not rec else f"{np.mean(rec):.2f} / {np.max(rec):.2f}",
                    f"{np.mean([r['time_s'] for r in rs]):.1f}", "; ".join(stops) or "-"])
    print(table(["Scenario", "Completed", "Runs with a fault raised", "Cover %", "Cover of treatable %", "Collateral %",
                 "Surgical frames outside allowed", "Surgical ms outside allowed", "Off-residue frames (strict)", "In no-fire zone",
                 "Recovery s (mean / max)", "Time s", "Stopped because"], out))
    if a.out:
        a.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
