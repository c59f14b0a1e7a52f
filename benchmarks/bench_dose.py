"""Dose ceiling of a plan: the dose a perfect controller would deliver (issue 11, "Dose, not only cover").

    python benchmarks/bench_dose.py [--seeds 100-109] [--profile top-hat|gaussian] [--power-plan]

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


def planned_power(xy: np.ndarray, laser: list[str], residue: np.ndarray, spot_diameter_px: float,
                  target_share: float = 0.6, substeps: int = 8) -> np.ndarray:
    """The per-frame power shares (0-1) that bring the ideal traversal's dose closest to a flat one
    over ``residue``: bounded least squares (SciPy ``lsq_linear``) on the sparse frame-to-pixel dose
    matrix of a top-hat spot, towards ``target_share`` of the full-power median dose. What a
    planned power profile could reach, with the plan's geometry as it is."""
    import scipy.sparse as sp
    from scipy.optimize import lsq_linear

    h, w = residue.shape
    r = spot_diameter_px / 2
    on = np.flatnonzero(np.asarray([s == "surgical" for s in laser[:-1]]))
    t = (np.arange(substeps) + 0.5) / substeps
    reach = int(np.ceil(r)) + 1
    oy, ox = np.meshgrid(np.arange(-reach, reach + 1), np.arange(-reach, reach + 1), indexing="ij")
    idx, cols = [], []
    for j, k in enumerate(on):
        for px, py in xy[k][None] * (1 - t)[:, None] + xy[k + 1][None] * t[:, None]:
            ys, xs = int(round(py)) + oy, int(round(px)) + ox
            m = (np.hypot(xs - px, ys - py) <= r) & (ys >= 0) & (ys < h) & (xs >= 0) & (xs < w)
            idx.append(ys[m] * w + xs[m])
            cols.append(np.full(int(m.sum()), j))
    rows_, cols_ = np.concatenate(idx), np.concatenate(cols)
    A = sp.csr_matrix((np.full(len(rows_), 1.0 / substeps), (rows_, cols_)), shape=(h * w, len(on)))
    A = A[np.flatnonzero(residue.ravel())]
    target = target_share * float(np.median(A @ np.ones(len(on))))
    share = np.zeros(len(laser))
    share[on] = lsq_linear(A, np.full(A.shape[0], target), bounds=(0.0, 1.0), lsmr_tol="auto", max_iter=200).x
    return share


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="100-109")
    ap.add_argument("--profile", default="top-hat", choices=("top-hat", "gaussian"))
    ap.add_argument("--speed", type=float, default=1.0, help="ideal spot speed, px per frame")
    ap.add_argument("--power-plan", action="store_true",
                    help="also fit a per-frame power profile (bounded least squares) for two plans: the "
                         "ceiling a planned power could reach")
    a = ap.parse_args()
    lo, _, hi = a.seeds.partition("-")
    seeds = range(int(lo), int(hi or lo) + 1)
    d, mm = 5.0, 0.12
    print(f"# Dose ceiling (ideal constant-speed traversal, {a.profile} spot d = 5 px, bench scenes "
          f"{seeds.start}-{seeds.stop - 1}) -- {machine()}, git {git_rev()}\n")
    rows = []
    for overlap in (0.25, 0.4):
        for edge in (0.0, 0.25, 0.75, 1.25):
            uni, under, over, spill, uni_p = [], [], [], [], []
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
                if a.power_plan and (overlap, edge) in ((0.25, 0.25), (0.25, 0.75)):
                    share = planned_power(xy, laser, scene.labels > 0, d)
                    uni_p.append(dose_stats(dose_map(xy, laser, scene.labels.shape, dt_s=0.04, spot_diameter_px=d,
                                                     mm_per_px=mm, profile=a.profile, power_share=share),
                                            scene.labels > 0, mm).uniform_pct)
            default = " (default)" if (overlap, edge) == (0.25, 0.25) else ""
            rows.append([f"{overlap:.2f}{default}", f"{edge:.2f}", f"{np.mean(uni):.1f}", f"{np.mean(under):.1f}",
                         f"{np.mean(over):.1f}", f"{np.mean(spill):.1f}",
                         f"{np.mean(uni_p):.1f}" if uni_p else "-"])
    print(table(["overlap (share of d)", "edge offset px", "within ±25 % of median, mean %", "under, %",
                 "over, %", "energy on healthy tissue, %", "with a planned power profile, within ±25 %"], rows))


if __name__ == "__main__":
    main()
