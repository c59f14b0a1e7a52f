"""Markdown tables of a ``lasersteer bench`` run, for benchmarks/RESULTS.md.

    python benchmarks/bench_tables.py out/bench_truth/bench.json [out/bench_detection/bench.json ...]

For each file: the side-by-side summary (one row per controller and Jacobian, with the
time ratio to the paper's mode), then the paper's Table 1 layout per controller
(Test, Number of regions, Mean error, STD, Cover) with our extra columns.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import table  # noqa: E402


def _f(v) -> str:
    return "-" if v is None or v == "-" else (f"{v:.2f}" if isinstance(v, float) else str(v))


def main() -> None:
    for path in sys.argv[1:]:
        data = json.loads(Path(path).read_text())
        src = data["regions_from"]
        paper_t = next((s["procedure_time_s"] for s in data["summary"] if s["controller"] == "paper"), None)
        rows = []
        for s in data["summary"]:
            ratio = "-" if not paper_t else f"{s['procedure_time_s'] / paper_t:.2f}"
            runs = data["runs"][f"{s['controller']}/{s['jacobian']}"]
            median = float(np.median([r["median_error_um"] for r in runs if r["median_error_um"] is not None]))
            dose = float(np.mean([r["dose_uniform_pct"] for r in runs]))
            rows.append([s["controller"], s["jacobian"], _f(s["mean_error_um"]), _f(s["std_error_um"]), _f(median),
                         _f(s["coverage_pct"]), _f(s.get("coverage_planned_pct")), _f(s["desired_error_um"]),
                         _f(s["collateral_pct"]), _f(s["procedure_time_s"]), ratio, _f(s["identification_time_s"]),
                         _f(s["paused_time_s"]), s["fault_events"], _f(dose),
                         s["surgical_frames_off_region"], s["surgical_frames_outside_allowed"], s["completed"],
                         _f(s["realtime_factor"])])
        print(f"Summary, regions from {src} ({path}):\n")
        print(table(["controller", "Jacobian", "mean error µm", "STD µm", "median error µm", "cover %",
                     "cover of planned regions %", "error at waypoint µm", "collateral %", "time s",
                     "time / paper mode", "identification s", "paused s", "fault events",
                     "dose within ±25 % (mean %)", "off-residue surgical frames", "outside allowed (d/2)",
                     "completed", "sim speed x real time"], rows))
        print()
        for key, runs in data["runs"].items():
            rows = [[i, r["regions_true"], _f(r["mean_error_um"]), _f(r["std_error_um"]), _f(r["coverage_pct"]),
                     _f(r.get("coverage_planned_pct")), _f(r["desired_error_um"]), _f(r["collateral_pct"]),
                     _f(r["procedure_time_s"]), r["surgical_frames_off_region"],
                     r["surgical_frames_outside_allowed"]] for i, r in enumerate(runs, start=1)]
            print(f"Table 1, {key}, regions from {src}:\n")
            print(table(["Test", "Number of regions", "Mean error (µm)", "STD (µm)", "Cover (%)",
                         "cover of planned regions (%)", "error at waypoint (µm)", "collateral (%)", "time (s)",
                         "off-residue surgical frames", "outside allowed"], rows))
            print()


if __name__ == "__main__":
    main()
