"""Coverage metrics shared by the planner's benchmarks and the closed loop.

coverage:   share of region pixels whose centre came within d/2 of the spot centre
            while the surgical laser was on;
collateral: healthy pixels (label 0) so swept, as a share of the region area;
length ratio: laser path length over the lower bound area / d (a spot of
            diameter d sweeps at most d pixels of area per pixel travelled).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

from .geometry import polyline_length, swept_mask

__all__ = ["CoverageStats", "coverage_stats"]


@dataclass(frozen=True)
class CoverageStats:
    """Coverage of a set of regions by laser-on polylines.

    Attributes:
        coverage: share of region pixels swept, in [0, 1].
        collateral: healthy pixels swept / region pixels.
        scan_length_px: total laser-on path length.
        length_ratio: scan_length_px / (region area / d).
        region_px: number of region pixels.
    """

    coverage: float
    collateral: float
    scan_length_px: float
    length_ratio: float
    region_px: int


def coverage_stats(region_mask: np.ndarray, laser_on: Iterable[np.ndarray], spot_diameter_px: float,
                   healthy_mask: np.ndarray | None = None, extra_length_px: float = 0.0) -> CoverageStats:
    """Coverage of ``region_mask`` (bool H x W) by the laser-on polylines.

    ``healthy_mask`` defaults to the complement of ``region_mask``; pass
    ``labels == 0`` when other regions share the image. ``extra_length_px`` is
    added to the path length used for the ratio (e.g. intra-region transits).
    """
    region = np.asarray(region_mask, bool)
    healthy = ~region if healthy_mask is None else np.asarray(healthy_mask, bool)
    polylines = [np.asarray(p, float).reshape(-1, 2) for p in laser_on]
    swept = swept_mask(region.shape, polylines, spot_diameter_px / 2.0)
    n_region = int(region.sum())
    length = sum(polyline_length(p) for p in polylines)
    lower = n_region / spot_diameter_px if n_region else 1.0
    return CoverageStats(
        coverage=float((swept & region).sum() / max(n_region, 1)),
        collateral=float((swept & healthy).sum() / max(n_region, 1)),
        scan_length_px=float(length),
        length_ratio=float((length + extra_length_px) / lower),
        region_px=n_region,
    )
