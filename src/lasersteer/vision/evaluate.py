"""Scoring detections against ground truth (used by the tests and benchmarks/bench_vision.py)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..regions import Region, rasterise_region, regions_to_labels

__all__ = ["RegionMatch", "match_regions", "regions_to_labels"]


@dataclass(frozen=True)
class RegionMatch:
    """One-to-one matching of detected to true regions at IoU >= ``min_iou``.

    ious: IoU of each matched pair; false_positives: detections matched to no
    truth; misses: true regions matched by no detection.
    """

    ious: tuple[float, ...]
    false_positives: int
    misses: int
    n_true: int
    n_detected: int

    @property
    def recall(self) -> float:
        return len(self.ious) / self.n_true if self.n_true else 1.0

    @property
    def precision(self) -> float:
        return len(self.ious) / self.n_detected if self.n_detected else 1.0


def match_regions(detected: np.ndarray, truth: np.ndarray, min_iou: float = 0.3) -> RegionMatch:
    """Match the label images ``detected`` and ``truth`` (0 = background) region by region."""
    d_ids = [int(v) for v in np.unique(detected) if v]
    t_ids = [int(v) for v in np.unique(truth) if v]
    if not d_ids or not t_ids:
        return RegionMatch((), len(d_ids), len(t_ids), len(t_ids), len(d_ids))
    # Joint histogram gives every intersection in one pass.
    d_index = {v: i for i, v in enumerate(d_ids)}
    t_index = {v: i for i, v in enumerate(t_ids)}
    dm = np.zeros(detected.shape, np.int64) - 1
    tm = np.zeros(truth.shape, np.int64) - 1
    for v, i in d_index.items():
        dm[detected == v] = i
    for v, i in t_index.items():
        tm[truth == v] = i
    both = (dm >= 0) & (tm >= 0)
    inter = np.zeros((len(d_ids), len(t_ids)))
    np.add.at(inter, (dm[both], tm[both]), 1)
    d_area = np.bincount(dm[dm >= 0], minlength=len(d_ids)).astype(float)
    t_area = np.bincount(tm[tm >= 0], minlength=len(t_ids)).astype(float)
    iou = inter / (d_area[:, None] + t_area[None, :] - inter)
    rows, cols = linear_sum_assignment(-iou)
    good = [(r, c) for r, c in zip(rows, cols) if iou[r, c] >= min_iou]
    ious = tuple(float(iou[r, c]) for r, c in good)
    return RegionMatch(ious, len(d_ids) - len(good), len(t_ids) - len(good), len(t_ids), len(d_ids))
