"""The plant family benchmark: the steering on drives it was not tuned on, through dask.distributed.

    python benchmarks/bench_family.py --seeds 4400-4599 [--jacobian estimated] [--regions-from truth]
        [--scheduler ADDRESS] [--workers 2] [--variant '{"control": {"kp": 15}}'] [--out DIR]
        (another camera: --variant '{"plant": {"frame_rate_hz": 60}}')

Each seed draws one drive from :func:`lasersteer.sim.family.sample_drive` (2-9 actuators, gains
over 20x, lag, stiction, backlash, nonlinearity, 1-3 frames of latency, noise; 10 % of draws are
the Panda + tool) and one scene with 3-5 residues, and runs a whole procedure. Runs go to a
``dask.distributed`` cluster: a ``LocalCluster`` on this machine by default, or the scheduler at
``--scheduler``. One table per run set (each ``--variant``), printed and written as Markdown and
JSON. Settings were tuned on seeds 0-39 (``FAMILY_TUNE_SEEDS``); seeds 4400-4599
(``FAMILY_REPORT_SEEDS``) are the report set, never tuned on.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import git_rev, machine, table, with_variant  # noqa: E402

PANDA_SHARE = 0.1

# One thread per worker process: BLAS and OpenCV thread pools on a 2-core machine only fight.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")


def run_one(args: tuple) -> dict:
    """One family member, one procedure (runs on a dask worker)."""
    seed, jacobian, regions_from, variant, max_time_s = args
    import cv2

    cv2.setNumThreads(1)
    from lasersteer.sim.family import sample_drive
    from lasersteer.sim.loop import SimConfig, simulate

    drive = sample_drive(seed, panda_share=PANDA_SHARE)
    cfg = with_variant(SimConfig(seed=seed, n_regions=3 + seed % 3, jacobian=jacobian, regions_from=regions_from,
                                 drive=drive, max_time_s=max_time_s), variant)
    t0 = time.perf_counter()
    try:
        m = simulate(cfg).metrics
    except Exception as exc:  # noqa: BLE001 - a crash is a failed run, and the table says so
        import traceback

        return {"seed": seed, "drive": drive.describe(), "completed": False, "stop_reason": f"crashed: {exc!r}",
                "traceback": traceback.format_exc(), "median_error_um": None, "mean_error_um": None,
                "mean_error_px": None, "coverage_pct": 0.0, "coverage_planned_pct": 0.0, "collateral_pct": 0.0,
                "procedure_time_s": None, "identification_time_s": None, "paused_time_s": None, "fault_events": 0,
                "surgical_frames_outside_allowed": 0, "untreated_regions": [], "n_actuators": drive.n_actuators,
                "latency_frames": drive.latency_frames, "wall_s": time.perf_counter() - t0, "median_error_px": None}
    keep = ("seed", "drive", "completed", "stop_reason", "median_error_um", "mean_error_um", "mean_error_px",
            "coverage_pct", "coverage_planned_pct", "collateral_pct", "procedure_time_s", "identification_time_s",
            "paused_time_s", "fault_events", "surgical_frames_outside_allowed", "untreated_regions",
            "identified_delay_frames", "dose_uniform_pct", "gate_refusals", "untold_late_answer_seen",
            "faint_spots_rejected")
    out = {k: m.get(k) for k in keep}
    out["n_actuators"] = drive.n_actuators
    out["latency_frames"] = drive.latency_frames
    out["wall_s"] = time.perf_counter() - t0
    out["median_error_px"] = None if m.get("median_error_um") is None else m["median_error_um"] / 120.0
    return out


def summarise(rows: list[dict]) -> list[list]:
    """The run set's table rows: goal metrics over runs."""
    def vals(key):
        return np.array([r[key] for r in rows if r.get(key) is not None], float)

    cover = vals("coverage_planned_pct")
    err = vals("median_error_px")
    done = sum(bool(r["completed"]) for r in rows)
    return [
        ["runs", len(rows), ""],
        ["completed", f"{done}/{len(rows)} ({100 * done / max(len(rows), 1):.1f} %)", ">= 99 %"],
        ["cover of planned regions, median %", f"{np.median(cover):.2f}" if len(cover) else "-", ">= 99.5"],
        ["cover of planned regions, 5th percentile %", f"{np.percentile(cover, 5):.2f}" if len(cover) else "-",
         ">= 99 (95 % of runs)"],
        ["runs with cover >= 99 %", f"{np.mean(cover >= 99.0) * 100:.1f} %" if len(cover) else "-", ">= 95 %"],
        ["surgical frames outside the allowed area", int(sum(r["surgical_frames_outside_allowed"] for r in rows)), "0"],
        ["median path error, median over runs (px)", f"{np.median(err):.3f}" if len(err) else "-", "<= 0.15"],
        ["median path error, median over runs (µm)", f"{np.median(err) * 120:.1f}" if len(err) else "-", "<= 18"],
        ["mean path error, mean over runs (µm)", f"{np.mean(vals('mean_error_um')):.1f}", ""],
        ["collateral, median %", f"{np.median(vals('collateral_pct')):.2f}", "<= 1.5"],
        ["collateral, mean %", f"{np.mean(vals('collateral_pct')):.2f}", ""],
        ["runs that crashed", sum(str(r.get("stop_reason") or "").startswith("crashed") for r in rows), "0"],
        ["fault events (fault-free runs)", int(sum(r["fault_events"] for r in rows)), "0"],
        ["runs with a fault event", int(sum(r["fault_events"] > 0 for r in rows)), "0"],
        ["procedure time, median s", f"{np.median(vals('procedure_time_s')):.1f}", ""],
        ["identification time, median s", f"{np.median(vals('identification_time_s')):.1f}", ""],
        ["dose within ±25 % of the median, median %", f"{np.median(vals('dose_uniform_pct')):.1f}"
         if len(vals("dose_uniform_pct")) else "-", ""],
    ]


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            out.extend(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="4400-4599", help="ranges and lists: 0-39 or 1,2,5-9")
    ap.add_argument("--jacobian", default="estimated", choices=("estimated", "model"))
    ap.add_argument("--regions-from", default="truth", choices=("truth", "detection"))
    ap.add_argument("--variant", action="append", default=None,
                    help="JSON SimConfig overrides, a nested 'control' for ControlConfig, 'monitor' for "
                         "MonitorConfig and 'gate' for GateConfig (repeatable: one run set each)")
    ap.add_argument("--scheduler", default=None, help="address of a dask scheduler (default: a LocalCluster here)")
    ap.add_argument("--workers", type=int, default=2, help="LocalCluster workers")
    ap.add_argument("--max-time", type=float, default=400.0, help="time limit of one procedure, s")
    ap.add_argument("--out", type=Path, default=None, help="write family.md and family.json here")
    ap.add_argument("--show-failures", action="store_true")
    a = ap.parse_args()
    from distributed import Client, LocalCluster, as_completed
    from rich.progress import Progress

    seeds = _seeds(a.seeds)
    variants = [json.loads(v) for v in (a.variant or ["{}"])]
    if a.scheduler:
        client = Client(a.scheduler)
    else:
        client = Client(LocalCluster(n_workers=a.workers, threads_per_worker=1, processes=True,
                                     dashboard_address=None))
    print(f"# Plant family: {len(seeds)} drives, {a.jacobian} Jacobian, regions from {a.regions_from} -- "
          f"{machine()}, git {git_rev()}\n")
    results = []
    try:
        for variant in variants:
            jobs = [(s, a.jacobian, a.regions_from, variant, a.max_time) for s in seeds]
            futures = client.map(run_one, jobs, pure=False)
            rows = []
            with Progress(transient=True) as bar:
                task = bar.add_task(f"variant {json.dumps(variant)}", total=len(futures))
                for fut in as_completed(futures):
                    rows.append(fut.result())
                    bar.advance(task)
            rows.sort(key=lambda r: r["seed"])
            tab = table(["metric", "value", "goal"], summarise(rows))
            print(f"## Variant {json.dumps(variant)}\n\n{tab}\n")
            if a.show_failures:
                for r in rows:
                    if not r["completed"] or r["fault_events"] or (r["coverage_planned_pct"] or 0) < 99.0 or \
                            r["surgical_frames_outside_allowed"]:
                        print(f"  seed {r['seed']}: {r['drive']}: completed={r['completed']} "
                              f"({r['stop_reason']}), cover {r['coverage_planned_pct']:.2f}, "
                              f"faults {r['fault_events']}, outside {r['surgical_frames_outside_allowed']}, "
                              f"median error {r['median_error_um'] or float('nan'):.1f} um")
            results.append({"variant": variant, "rows": rows, "table": tab})
    finally:
        client.close()
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "family.json").write_text(json.dumps({"seeds": seeds, "jacobian": a.jacobian,
                                                       "regions_from": a.regions_from, "results": results}, indent=1))
        (a.out / "family.md").write_text("\n\n".join(f"Variant {json.dumps(r['variant'])}\n\n{r['table']}"
                                                     for r in results) + "\n")


if __name__ == "__main__":
    main()
