"""Per-pixel detector models side by side on development sets (a retraining's first check).

    python benchmarks/compare_detectors.py MODEL.npz [MODEL.npz ...] [--veto CNN.onnx]
        [--vocalfolds ../shared/data/vocalfolds]

Each model runs as the default detector does (with the shipped U-Net's veto, or ``--veto``'s) on
the same frames: randomised views with small residues (radii 5-9 px, seeds 8200..), the training
ranges (8000..), the held-out ranges (8000..), ``BRIGHT_RANGES`` (8500..), ``SOFT_RANGES``
(8600..), the project's renderer (``native_view``, 8300..) and the real sequences. These seeds are development seeds: a
model chosen here is reported by ``bench_vision.py`` on its own seeds (5000.., 6000.., 7000..,
7500..). Retrain with ``benchmarks/train_detector.py --out M.npz [--radius 5,30] [--soft 0.3]``.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import git_rev, machine, table  # noqa: E402

from lasersteer.regions import regions_to_labels  # noqa: E402
from lasersteer.sim.randomize import (BRIGHT_RANGES, HELD_OUT_RANGES, SOFT_RANGES, TRAIN_RANGES,  # noqa: E402
                                      native_view, random_view)
from lasersteer.vision.evaluate import match_regions  # noqa: E402
from lasersteer.vision.residues import detect  # noqa: E402

SETS = (("small residues, radii 5-9 px (8200..)", replace(TRAIN_RANGES, radius_px=(5.0, 9.0)), 8200, 40),
        ("training ranges (8000..)", TRAIN_RANGES, 8000, 60),
        ("held-out ranges (8000..)", HELD_OUT_RANGES, 8000, 40),
        ("BRIGHT (8500..)", BRIGHT_RANGES, 8500, 30),
        ("SOFT (8600..)", SOFT_RANGES, 8600, 30),
        ("the renderer's own views (8300..)", None, 8300, 30))
SEQUENCES = ("patient1/seq1", "patient1/seq2", "patient2/seq5", "patient2/seq6")


def synthetic_cell(find, ranges, base: int, n: int) -> str:
    """'recall / mean IoU / false regions' over n seeded views."""
    n_true = n_match = fp = 0
    ious = []
    for s in range(base, base + n):
        v = native_view(s) if ranges is None else random_view(s, ranges)
        m = match_regions(regions_to_labels(find(v.image), v.labels.shape), v.labels)
        n_true, n_match, fp = n_true + m.n_true, n_match + len(m.ious), fp + m.false_positives
        ious += m.ious
    return f"{n_match / max(n_true, 1):.3f} / {np.mean(ious) if ious else 0:.3f} / {fp}"


def real_cell(find, root: Path, seq: str) -> str:
    """'union IoU / false regions' (union IoU '-' on a sequence without lesion)."""
    unions, fp = [], 0
    for p in sorted((root / "img" / seq).glob("*.png")):
        img = cv2.imread(str(p))
        lesion = cv2.imread(str(root / "annot" / seq / p.name), cv2.IMREAD_UNCHANGED) == 4
        det = regions_to_labels(find(img), lesion.shape)
        for rid in np.unique(det[det > 0]):
            own = det == rid
            fp += int((own & lesion).sum() < 0.3 * own.sum())
        if lesion.any():
            unions.append(((det > 0) & lesion).sum() / max(((det > 0) | lesion).sum(), 1))
    return f"{np.mean(unions):.3f} / {fp}" if unions else f"- / {fp}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("models", nargs="+", type=Path)
    ap.add_argument("--vocalfolds", type=Path,
                    default=Path(__file__).resolve().parents[2] / "shared" / "data" / "vocalfolds")
    ap.add_argument("--veto", type=Path, default=None,
                    help="the U-Net (.onnx) whose second opinion every model gets (default: the shipped one)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    from lasersteer.vision.cnn import default_cnn, load_cnn
    from lasersteer.vision.learned import load_model

    veto = default_cnn() if args.veto is None else load_cnn(args.veto)
    finders = []
    for path in args.models:
        model = load_model(path)
        finders.append(lambda img, model=model: detect(img, model=model, veto_model=veto).regions)
    print(f"machine: {machine()}, git {git_rev()}, one thread; each model with the "
          f"{'shipped U-Net' if args.veto is None else args.veto.name}'s veto\n")
    rows = [[f"{name}: recall / IoU / false"] + [synthetic_cell(f, ranges, base, n) for f in finders]
            for name, ranges, base, n in SETS]
    if args.vocalfolds.exists():
        rows += [[f"real {seq}: union IoU / false"] + [real_cell(f, args.vocalfolds, seq) for f in finders]
                 for seq in SEQUENCES]
    print(table(["set"] + [p.name for p in args.models], rows))


if __name__ == "__main__":
    main()
