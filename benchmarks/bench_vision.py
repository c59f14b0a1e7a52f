"""Vision benchmark (paper §II-A): detection quality, spot precision and per-frame latency.

    python benchmarks/bench_vision.py [--scenes 50] [--vocalfolds ../shared/data/vocalfolds]

Synthetic: scenes from lasersteer.sim.endoscope (seeds 1000..), 1-6 residues and
8-30 glints each; matching at IoU >= 0.3 (Hungarian). A false region on a glint
is a detection matched to no residue whose pixels are at least 10 % glint.
Confusers: 30 more scenes (seeds 2000..) with 2-5 whitish cords or lit rims of dark
recesses each besides residues and glints, detected with and without the elongation
filter (``DetectorConfig.max_elongation``); a false region on a confuser is one matched
to no residue whose pixels are at least 30 % confuser.
Real: the vocal-fold frames, class 4 as truth; IoU of the union of detections
against the union of lesion pixels, per frame, and detections matched to no lesion.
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

from lasersteer.sim.endoscope import make_scene  # noqa: E402
from lasersteer.vision.detect import DetectorConfig, detect_regions, detect_spot, find_spot  # noqa: E402
from lasersteer.vision.evaluate import match_regions, regions_to_labels  # noqa: E402
from lasersteer.vision.track import Tracker  # noqa: E402


def pct(ts, q):
    return f"{1e3 * np.percentile(ts, q):.2f}"


def false_regions_on(found, det: np.ndarray, labels: np.ndarray, mask: np.ndarray, min_share: float) -> int:
    """Detections (ids of ``det``) that are mostly not residue and at least ``min_share`` on ``mask``."""
    n = 0
    for r in found:
        own = det == r.id
        n += int((own & (labels > 0)).sum() < 0.3 * own.sum() and (own & mask).sum() >= min_share * own.sum())
    return n


def confuser_rows(n_scenes: int) -> list[list]:
    """Detection on scenes with cords and lit rims, with and without the elongation filter."""
    configs = [("elongation filter (default)", DetectorConfig()),
               ("no elongation filter", DetectorConfig(max_elongation=float("inf")))]
    rows = []
    for name, cfg in configs:
        rng = np.random.default_rng(0)
        ious, n_true, n_det, n_match, fp, fp_conf = [], 0, 0, 0, 0, 0
        for k in range(n_scenes):
            scene = make_scene(2000 + k, n_regions=int(rng.integers(1, 6)), n_glints=int(rng.integers(8, 31)),
                               n_confusers=int(rng.integers(2, 6)))
            frame = scene.render(None, laser="off", rng=rng)
            found = detect_regions(frame.image, cfg)
            det = regions_to_labels(found, frame.labels.shape)
            m = match_regions(det, frame.labels)
            ious += m.ious
            n_true, n_det, n_match, fp = n_true + m.n_true, n_det + m.n_detected, n_match + len(m.ious), \
                fp + m.false_positives
            fp_conf += false_regions_on(found, det, frame.labels, scene.confusers, 0.3)
        rows.append([name, f"{n_match / n_true:.3f}", f"{n_match / max(n_det, 1):.3f}", f"{np.mean(ious):.3f}",
                     fp, fp_conf])
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenes", type=int, default=50)
    ap.add_argument("--confuser-scenes", type=int, default=30)
    ap.add_argument("--vocalfolds", type=Path,
                    default=Path(__file__).resolve().parents[2] / "shared" / "data" / "vocalfolds")
    args = ap.parse_args()
    print(f"machine: {machine()}")
    rng = np.random.default_rng(0)
    ious, n_true, n_det, n_match, fp, fp_glint = [], 0, 0, 0, 0, 0
    spot_err, spot_miss, spot_false, n_spot, n_nospot = [], 0, 0, 0, 0
    t_detect = []
    for k in range(args.scenes):
        scene = make_scene(1000 + k, n_regions=int(rng.integers(1, 7)), n_glints=int(rng.integers(8, 31)))
        frame = scene.render(None, laser="off", rng=rng)
        t = time.perf_counter()
        found = detect_regions(frame.image)
        t_detect.append(time.perf_counter() - t)
        det = regions_to_labels(found, frame.labels.shape)
        m = match_regions(det, frame.labels)
        ious += m.ious
        n_true += m.n_true
        n_det += m.n_detected
        n_match += len(m.ious)
        fp += m.false_positives
        fp_glint += false_regions_on(found, det, frame.labels, frame.glints, 0.1)
        ys, xs = np.nonzero(scene.fov & ~scene.glints)
        for laser in ("aim", "aim", "surgical"):
            i = rng.integers(len(xs))
            true = (xs[i] + rng.uniform(-0.5, 0.5), ys[i] + rng.uniform(-0.5, 0.5))
            got = detect_spot(scene.render(true, laser=laser, rng=rng).image)
            n_spot += 1
            if got is None:
                spot_miss += 1
            else:
                spot_err.append(np.hypot(got[0] - true[0], got[1] - true[1]))
        for _ in range(2):
            n_nospot += 1
            spot_false += detect_spot(scene.render(None, laser="off", rng=rng).image) is not None
    e = np.array(spot_err)
    print(f"\nSynthetic scenes ({args.scenes}, {n_true} residues)\n")
    print(table(["recall", "precision", "mean IoU (matched)", "regions with IoU >= 0.9 (%)", "false regions",
                 "false regions on glints", "spot RMS px", "spot p95 px", "spot missed", "spot false (no spot)"],
                [[f"{n_match / n_true:.3f}", f"{n_match / max(n_det, 1):.3f}", f"{np.mean(ious):.3f}",
                  f"{100 * np.mean(np.array(ious) >= 0.9):.0f}", fp, fp_glint,
                  f"{np.sqrt((e ** 2).mean()):.3f}", f"{np.percentile(e, 95):.3f}", f"{spot_miss}/{n_spot}",
                  f"{spot_false}/{n_nospot}"]]))

    print(f"\nSynthetic scenes with confusers ({args.confuser_scenes}, 2-5 cords or lit rims each)\n")
    print(table(["detector", "recall", "precision", "mean IoU (matched)", "false regions", "false regions on confusers"],
                confuser_rows(args.confuser_scenes)))

    if args.vocalfolds.exists():
        rows = []
        for p in sorted((args.vocalfolds / "img").rglob("*.png")):
            img = cv2.imread(str(p))
            lab = cv2.imread(str(p).replace("/img/", "/annot/"), cv2.IMREAD_UNCHANGED)
            truth = lab == 4
            _, truth_lbl = cv2.connectedComponents(truth.astype(np.uint8), connectivity=8)
            row = [p.relative_to(args.vocalfolds / "img").as_posix()]
            for cfg in (DetectorConfig(), DetectorConfig(max_elongation=float("inf"))):
                found = detect_regions(img, cfg)
                det = regions_to_labels(found, truth.shape)
                union = ((det > 0) & truth).sum() / max(((det > 0) | truth).sum(), 1)
                m = match_regions(det, truth_lbl)
                row += [f"{union:.3f}", len(found), m.false_positives]
            rows.append(row)
        rows.append(["mean", f"{np.mean([float(r[1]) for r in rows]):.3f}", "", sum(r[3] for r in rows),
                     f"{np.mean([float(r[4]) for r in rows]):.3f}", "", sum(r[6] for r in rows)])
        print("\nReal frames, vocalfolds class 4 (IoU of all detections vs all lesion pixels)\n")
        print(table(["frame", "IoU", "regions detected", "false regions", "IoU, no elongation filter",
                     "regions", "false regions"], rows))

    # Latency on one core's worth of work per frame.
    scene = make_scene(7, n_regions=6, n_glints=15)
    frames = [scene.render((300 + i, 300 + 0.5 * i), offset_px=(0.3 * i, 0.1 * i), rng=rng).image
              for i in range(120)]
    t_near, t_full, t_track = [], [], []
    for i, f in enumerate(frames):
        t = time.perf_counter()
        find_spot(f, (300 + i, 300 + 0.5 * i))
        t_near.append(time.perf_counter() - t)
        t = time.perf_counter()
        find_spot(f, None)
        t_full.append(time.perf_counter() - t)
    tracker = Tracker(frames[0])
    for f in frames[1:]:
        t = time.perf_counter()
        tracker.update(f)
        t_track.append(time.perf_counter() - t)
    print(f"\nLatency per 768x576 frame, ms ({len(tracker._tracks)} regions tracked, one CSRT update every "
          f"{tracker.region_every} frames)\n")
    print(table(["step", "median", "p95"], [
        ["full region detection", pct(t_detect, 50), pct(t_detect, 95)],
        ["spot search, whole frame", pct(t_full, 50), pct(t_full, 95)],
        ["spot search, near last position", pct(t_near, 50), pct(t_near, 95)],
        ["tracker update (spot + global shift + round-robin CSRT)", pct(t_track, 50), pct(t_track, 95)],
    ]))


if __name__ == "__main__":
    main()
