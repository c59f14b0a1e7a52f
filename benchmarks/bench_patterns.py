"""Coverage-pattern benchmark (paper §II-B): coverage, collateral and scan length per pattern.

    python benchmarks/bench_patterns.py [--shapes 200] [--vocalfolds ../shared/data/vocalfolds]

coverage   = share of region pixels within d/2 of the laser-on path;
collateral = healthy pixels within d/2 of it, as a share of region area;
length     = (laser-on + intra-region transit length) / (area / d).
Shapes: random smooth blobs, a third each convex (ellipses), mildly and strongly
non-convex, radius 8-40 px, elongation 1-4, a quarter with a hole; and the
lesion masks (class 4) of the real vocal-fold frames, if present.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, table  # noqa: E402

from lasersteer import PATTERNS, coverage_stats, regions_from_labels, scan_region  # noqa: E402
from lasersteer.sim.shapes import random_blob  # noqa: E402


def random_masks(rng, n):
    for i in range(n):
        m = np.zeros((200, 200), np.uint8)
        irr = (0.0, 0.3, 0.6)[i % 3]
        r = rng.uniform(8, 40)
        blob = random_blob(rng, (100, 100), r, irregularity=irr, elongation=rng.uniform(1, 4))
        cv2.fillPoly(m, [np.round(blob).astype(np.int32)], 1)
        if rng.uniform() < 0.25 and r > 20:
            hole = random_blob(rng, (100, 100), r * 0.25, irregularity=0.1)
            cv2.fillPoly(m, [np.round(hole).astype(np.int32)], 0)
        yield m


def vocalfold_masks(root: Path):
    for p in sorted((root / "annot").rglob("*.png")):
        lab = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if lab is not None:
            yield p.relative_to(root).as_posix(), (lab == 4).astype(np.uint8)


def evaluate(mask, d):
    regions = regions_from_labels(mask)
    out = {p: [] for p in PATTERNS}
    for reg in regions:
        # The region's own pixels: the component under its contour.
        own = np.zeros_like(mask)
        cv2.fillPoly(own, [np.round(reg.contour).astype(np.int32)], 1)
        own = (own > 0) & (mask > 0)
        for p in PATTERNS:
            t = time.perf_counter()
            pieces = scan_region(reg, p, d)
            dt = time.perf_counter() - t
            st = coverage_stats(own, [q.points for q in pieces if q.kind == "scan"], d, healthy_mask=mask == 0,
                                extra_length_px=sum(q.length_px for q in pieces if q.kind == "transit"))
            out[p].append((st.coverage, st.collateral, st.length_ratio, dt, reg.area_px))
    return out


def summarise(results, title):
    rows = []
    for p in PATTERNS:
        v = np.array(results[p])
        if len(v) == 0:
            continue
        w = v[:, 4] / v[:, 4].sum()
        rows.append([p, len(v), f"{100 * v[:, 0].mean():.2f}", f"{100 * v[:, 0].min():.2f}",
                     f"{100 * (v[:, 0] >= 0.995).mean():.1f}", f"{100 * v[:, 1].mean():.2f}",
                     f"{v[:, 2].mean():.3f}", f"{(w * v[:, 2]).sum():.3f}", f"{1e3 * np.median(v[:, 3]):.1f}"])
    print(f"\n{title}\n")
    print(table(["pattern", "regions", "coverage % (mean)", "coverage % (min)", "regions >= 99.5 % cov (%)",
                 "collateral % (mean)", "length / (area/d) (mean)", "length ratio (area-weighted)",
                 "plan ms (median)"], rows))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--shapes", type=int, default=200)
    ap.add_argument("--spot", type=float, default=5.0, help="spot diameter d, px")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--vocalfolds", type=Path,
                    default=Path(__file__).resolve().parents[2] / "shared" / "data" / "vocalfolds")
    args = ap.parse_args()
    print(f"machine: {machine()}; spot d = {args.spot:g} px")
    rng = np.random.default_rng(args.seed)
    agg = {p: [] for p in PATTERNS}
    for m in random_masks(rng, args.shapes):
        for p, v in evaluate(m, args.spot).items():
            agg[p] += v
    summarise(agg, f"Random shapes ({args.shapes} masks, seed {args.seed})")
    if args.vocalfolds.exists():
        agg = {p: [] for p in PATTERNS}
        names = []
        for name, m in vocalfold_masks(args.vocalfolds):
            if m.any():
                names.append(name)
                for p, v in evaluate(m, args.spot).items():
                    agg[p] += v
        summarise(agg, f"Real lesion masks, vocalfolds class 4 ({len(names)} frames, 512x512)")
    else:
        print(f"\n(vocalfolds data not found at {args.vocalfolds}; skipped)")


if __name__ == "__main__":
    main()
