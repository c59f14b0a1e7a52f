"""Dose ceiling of a plan: the dose a perfect controller would deliver (issue 11, "Dose, not only cover").

    python benchmarks/bench_dose.py [--seeds 100-109] [--profile top-hat|gaussian]

The closed loop's dose uniformity (share of the residue within ±25 % of its median dose) mixes
two causes: how the controller moves (stop-go, slowing in curves, waiting) and what the plan asks
for (how passes overlap, how close the outer pass runs to the edge). This benchmark removes the
first: every plan of the bench scenes (seeds 100-109, 3-5 residues, regions from truth) is
traversed by an ideal spot at one constant speed, the laser on exactly on scan segments, and its
dose map scored with :func:`lasersteer.metrics.dose_stats`, for several overlaps and edge offsets.
What it prints is the ceiling the controller cannot beat with that plan.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import git_rev, machine, table  # noqa: E402

from lasersteer.metrics import dose_map, dose_stats  # noqa: E402
from lasersteer.pipeline import plan_scan  # noqa: E402
from lasersteer.sim.endoscope import make_scene  # noqa: E402


def ideal_traversal(plan, step_px: float) -> tuple[np.ndarray, list[str]]:
    """Spot positions one frame apart at a constant ``step_px`` per frame, and the laser per frame."""
    xy, laser = [], []
    for seg in plan.segments:
        p = np.asarray(seg.points, float)
        if len(p) == 1:  # a single shot: one frame on the spot
            xy.append(p)
            laser.append("surgical" if seg.kind == "scan" else "aim")
            continue
        c = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
        m = max(2, int(np.ceil(c[-1] / step_px)) + 1)
        t = np.linspace(0.0, c[-1], m)
        q = np.column_stack([np.interp(t, c, p[:, 0]), np.interp(t, c, p[:, 1])])
        xy.append(q[:-1])
        laser += ["surgical" if seg.kind == "scan" else "aim"] * (m - 1)
    xy.append(plan.segments[-1].points[-1:])
    laser.append("off")
    return np.vstack(xy), laser


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="100-109")
    ap.add_argument("--profile", default="top-hat", choices=("top-hat", "gaussian"))
    ap.add_argument("--speed", type=float, default=1.0, help="ideal spot speed, px per frame")
    a = ap.parse_args()
    lo, _, hi = a.seeds.partition("-")
    seeds = range(int(lo), int(hi or lo) + 1)
    d, mm = 5.0, 0.12
    print(f"# Dose ceiling (ideal constant-speed traversal, {a.profile} spot d = 5 px, bench scenes "
          f"{seeds.start}-{seeds.stop - 1}) -- {machine()}, git {git_rev()}\n")
    rows = []
    for overlap in (0.25, 0.4):
        for edge in (0.0, 0.25, 0.75, 1.25):
            uni, under, over, spill = [], [], [], []
            for seed in seeds:
                scene = make_scene(seed, n_regions=3 + (seed - 100) % 3, radius_px=(10.0, 24.0), spot_diameter_px=d)
                plan = plan_scan(labels=scene.labels, start=(384.0, 288.0), spot_diameter_px=d, mm_per_px=mm, overlap=overlap,
                                 edge_offset_px=edge, small_regions="treat")
                xy, laser = ideal_traversal(plan, a.speed)
                st = dose_stats(dose_map(xy, laser, scene.labels.shape, dt_s=0.04, spot_diameter_px=d,
                                         mm_per_px=mm, profile=a.profile), scene.labels > 0, mm)
                uni.append(st.uniform_pct)
                under.append(st.under_pct)
                over.append(st.over_pct)
                spill.append(st.healthy_energy_pct)
            default = " (default)" if (overlap, edge) == (0.25, 0.25) else ""
            rows.append([f"{overlap:.2f}{default}", f"{edge:.2f}", f"{np.mean(uni):.1f}", f"{np.mean(under):.1f}",
                         f"{np.mean(over):.1f}", f"{np.mean(spill):.1f}"])
    print(table(["overlap (share of d)", "edge offset px", "within ±25 % of median, mean %", "under, %",
                 "over, %", "energy on healthy tissue, %"], rows))


if __name__ == "__main__":
    main()
