"""Dose ceiling of a plan: the dose a perfect controller would deliver (issue 11, "Dose, not only cover").

    python benchmarks/bench_dose.py [--seeds 100-109] [--profile top-hat|gaussian] [--wander 0.15] [--tune]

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
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import git_rev, machine, table  # noqa: E402

from lasersteer.metrics import dose_map, dose_stats  # noqa: E402
from lasersteer.pipeline import CLINICAL_MARGIN_PX, CLOSED_LOOP_OVERLAP, plan_scan  # noqa: E402
from lasersteer.planning.dose import ideal_traversal, plan_power  # noqa: E402
from lasersteer.sim.endoscope import make_scene  # noqa: E402


def wander(xy: np.ndarray, rms_px: float, seed: int) -> np.ndarray:
    """The traversal with a smooth random tracking error of about ``rms_px`` (a 5-frame moving average
    of white noise), for how sensitive a dose plan is to a spot slightly off its path."""
    if rms_px <= 0:
        return xy
    noise = np.random.default_rng(seed).normal(0.0, rms_px * np.sqrt(5.0), xy.shape)
    k = np.ones(5) / 5
    return xy + np.column_stack([np.convolve(noise[:, 0], k, "same"), np.convolve(noise[:, 1], k, "same")])


def _scenes(seeds, d: float, mm: float, overlap: float, edge: float):
    for seed in seeds:
        scene = make_scene(seed, n_regions=3 + (seed - 100) % 3, radius_px=(10.0, 24.0), spot_diameter_px=d)
        plan = plan_scan(labels=scene.labels, start=(384.0, 288.0), spot_diameter_px=d, mm_per_px=mm,
                         overlap=overlap, edge_offset_px=edge, small_regions="treat", dose_plan=False)
        yield seed, scene, plan


def _score(plan, scene, a, d: float, mm: float, wander_px: float = 0.0, seed: int = 0):
    xy, laser, share = ideal_traversal(plan, a.speed)
    xy = wander(xy, wander_px, seed)
    return dose_stats(dose_map(xy, laser, scene.labels.shape, dt_s=0.04, spot_diameter_px=d, mm_per_px=mm,
                               profile=a.profile, power_share=share), scene.labels > 0, mm)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="100-109")
    ap.add_argument("--profile", default="top-hat", choices=("top-hat", "gaussian"))
    ap.add_argument("--speed", type=float, default=1.0, help="ideal spot speed, px per frame")
    ap.add_argument("--wander", type=float, default=0.15,
                    help="tracking error (px rms) of the second scored traversal of each power-planned plan")
    ap.add_argument("--tune", action="store_true",
                    help="instead: the default plan's dose plan over a grid of target shares and smoothing weights")
    a = ap.parse_args()
    lo, _, hi = a.seeds.partition("-")
    seeds = range(int(lo), int(hi or lo) + 1)
    d, mm = 5.0, 0.12
    print(f"# Dose ceiling (ideal constant-speed traversal, {a.profile} spot d = 5 px, bench scenes "
          f"{seeds.start}-{seeds.stop - 1}) -- {machine()}, git {git_rev()}\n")
    rows = []
    if a.tune:
        plans = list(_scenes(seeds, d, mm, CLOSED_LOOP_OVERLAP, CLINICAL_MARGIN_PX))
        full = [_score(plan, scene, a, d, mm).median_j_mm2 for _, scene, plan in plans]
        for target in (0.5, 0.6, 0.7, 0.8, 0.9, 1.0):
            for smooth in (0.1, 0.3, 1.0):
                uni, wan, med, secs = [], [], [], 0.0
                for (seed, scene, plan), full_median in zip(plans, full):
                    t0 = time.perf_counter()
                    pp = plan_power(plan, profile=a.profile, target_share=target, smoothing=smooth)
                    secs += time.perf_counter() - t0
                    st = _score(pp, scene, a, d, mm)
                    uni.append(st.uniform_pct)
                    med.append(st.median_j_mm2 / full_median)
                    wan.append(_score(pp, scene, a, d, mm, a.wander, seed).uniform_pct)
                rows.append([f"{target:.1f}", f"{smooth:g}", f"{np.mean(uni):.1f}", f"{np.mean(wan):.1f}",
                             f"{np.mean(med):.2f}", f"{secs / len(plans):.2f}"])
        print(table(["target share", "smoothing", "within ±25 %, mean %", f"spot {a.wander:g} px off, mean %",
                     "median dose / full power's", "fit s per plan"], rows))
        return
    for overlap in (0.25, 0.4):
        for edge in (0.0, 0.25, 0.5, 0.75, 1.25):
            uni, under, over, spill, uni_p, wan_p, spill_p = [], [], [], [], [], [], []
            for seed, scene, plan in _scenes(seeds, d, mm, overlap, edge):
                st = _score(plan, scene, a, d, mm)
                uni.append(st.uniform_pct)
                under.append(st.under_pct)
                over.append(st.over_pct)
                spill.append(st.healthy_energy_pct)
                pp = plan_power(plan, profile=a.profile)
                st = _score(pp, scene, a, d, mm)
                uni_p.append(st.uniform_pct)
                spill_p.append(st.healthy_energy_pct)
                wan_p.append(_score(pp, scene, a, d, mm, a.wander, seed).uniform_pct)
            default = " (default)" if (overlap, edge) == (CLOSED_LOOP_OVERLAP, CLINICAL_MARGIN_PX) else ""
            rows.append([f"{overlap:.2f}{default}", f"{edge:.2f}", f"{np.mean(uni):.1f}", f"{np.mean(under):.1f}",
                         f"{np.mean(over):.1f}", f"{np.mean(spill):.1f}", f"{np.mean(uni_p):.1f}",
                         f"{np.mean(wan_p):.1f}", f"{np.mean(spill_p):.1f}"])
    print(table(["overlap (share of d)", "edge offset px", "full power: within ±25 % of median, mean %", "under, %",
                 "over, %", "energy on healthy tissue, %", "dose-planned power: within ±25 %",
                 f"dose-planned, spot {a.wander:g} px off", "dose-planned: energy on healthy tissue, %"], rows))


if __name__ == "__main__":
    main()
