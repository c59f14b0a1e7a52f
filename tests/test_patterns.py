import cv2
import numpy as np
import pytest
import shapely

from lasersteer import PATTERNS, PlanningError, coverage_stats, regions_from_labels, scan_region
from lasersteer.geometry import resample_polyline
from lasersteer.sim.shapes import random_blob

D = 5.0


def _shapes(seed, n, irregularity):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        m = np.zeros((150, 150), np.uint8)
        blob = random_blob(rng, (75, 75), rng.uniform(10, 40), irregularity=irregularity, elongation=rng.uniform(1, 3.5))
        cv2.fillPoly(m, [np.round(blob).astype(np.int32)], 1)
        out.append(m)
    return out


def _stats(mask, pattern, forward=True):
    (region,) = regions_from_labels(mask)
    pieces = scan_region(region, pattern, D, forward=forward)
    return region, pieces, coverage_stats(mask > 0, [p.points for p in pieces if p.kind == "scan"], D)


@pytest.mark.parametrize("pattern", ["raster", "contour"])
@pytest.mark.parametrize("irregularity, label", [(0.0, "convex"), (0.6, "non-convex")])
def test_sweeping_patterns_cover_at_least_99_5_percent(pattern, irregularity, label):
    covs = []
    for mask in _shapes(11, 12, irregularity):
        _, _, st = _stats(mask, pattern)
        covs.append(st.coverage)
        assert st.coverage >= 0.98, (label, st)
    assert np.mean(covs) >= 0.995
    if pattern == "raster":
        assert min(covs) >= 0.995


@pytest.mark.parametrize("pattern", PATTERNS)
def test_surgical_laser_only_inside_the_region(pattern):
    for mask in _shapes(3, 8, 0.5):
        region, pieces, _ = _stats(mask, pattern)
        assert pieces[0].kind == "scan" and pieces[-1].kind == "scan"
        kinds = [p.kind for p in pieces]
        assert all(a != b for a, b in zip(kinds, kinds[1:])), "pieces must alternate"
        for a, b in zip(pieces, pieces[1:]):
            assert np.allclose(a.points[-1], b.points[0]), "pieces must join"
        for p in pieces:
            if p.kind != "scan":
                continue
            dense = resample_polyline(p.points, 0.2)
            inside = shapely.contains_xy(region.polygon.buffer(1e-6), dense[:, 0], dense[:, 1])
            assert inside.all()


def test_sinusoid_is_the_papers_curve():
    mask = np.zeros((100, 160), np.uint8)
    cv2.ellipse(mask, (80, 50), (60, 18), 20, 0, 360, 1, -1)
    (region,) = regions_from_labels(mask)
    pieces = scan_region(region, "sinusoid", D)
    a, b = region.nodes
    u = (b - a) / np.linalg.norm(b - a)
    v = np.array([-u[1], u[0]])
    h = region.width_px / 2
    for p in pieces:
        x = (p.points - a) @ u
        y = (p.points - a) @ v
        assert np.allclose(y, h * np.sin(2 * np.pi * x / D), atol=1e-6)
        assert x.min() >= -1e-9 and x.max() <= np.linalg.norm(b - a) + 1e-9


def test_reverse_direction_starts_near_the_other_node():
    mask = np.zeros((100, 160), np.uint8)
    cv2.ellipse(mask, (80, 50), (60, 18), 0, 0, 360, 1, -1)
    (region,) = regions_from_labels(mask)
    for pattern in PATTERNS:
        fwd = scan_region(region, pattern, D, forward=True)
        rev = scan_region(region, pattern, D, forward=False)
        assert np.linalg.norm(fwd[0].points[0] - region.nodes[0]) < np.linalg.norm(fwd[0].points[0] - region.nodes[1])
        assert np.linalg.norm(rev[0].points[0] - region.nodes[1]) < np.linalg.norm(rev[0].points[0] - region.nodes[0])


def test_region_smaller_than_the_spot_gets_one_shot_at_its_centroid():
    mask = np.zeros((30, 30), np.uint8)
    mask[14:17, 14:17] = 1
    (region,) = regions_from_labels(mask)
    for pattern in PATTERNS:
        pieces = scan_region(region, pattern, D)
        assert len(pieces) == 1 and pieces[0].points.shape == (1, 2)
        assert np.allclose(pieces[0].points[0], [15, 15])


def test_thin_line_region_is_swept_along_its_axis():
    mask = np.zeros((40, 80), np.uint8)
    mask[20:22, 10:70] = 1
    _, pieces, st = _stats(mask, "contour")
    assert st.coverage >= 0.99


def test_contour_keeps_collateral_low_on_smooth_shapes():
    colls = [_stats(m, "contour")[2].collateral for m in _shapes(5, 10, 0.2)]
    assert np.mean(colls) <= 0.02


def test_bad_arguments():
    mask = np.zeros((40, 40), np.uint8)
    mask[10:30, 10:30] = 1
    (region,) = regions_from_labels(mask)
    with pytest.raises(PlanningError, match="unknown pattern"):
        scan_region(region, "spiral", D)
    with pytest.raises(PlanningError, match="positive"):
        scan_region(region, "raster", -1)


@pytest.mark.parametrize("pattern", ["contour", "raster"])
def test_the_outer_pass_along_a_diagonal_edge_is_straight_not_scalloped(pattern):
    # A pixel staircase at 45 degrees: its offset is arcs round every inner corner meeting in
    # cusps (~0.1 px deep, 1.4 px apart), which no loop at a camera's frame rate follows and which
    # the reference read as bends. The outer pass must run as straight as the edge it follows.
    n = 60
    yy, xx = np.mgrid[0:n, 0:n]
    mask = ((xx + yy <= 70) & (xx >= 5) & (yy >= 5)).astype(np.uint8)
    (region,) = regions_from_labels(mask)
    pieces = scan_region(region, pattern, D)
    pts = np.vstack([p.points for p in pieces if p.kind == "scan"])
    # The pass along the hypotenuse x + y = 70.5 (the staircase's mean line), d/2 - 0 inside it.
    offset = (70.5 - (pts[:, 0] + pts[:, 1])) / np.sqrt(2)
    far = (pts[:, 0] > 20) & (pts[:, 1] > 20)  # away from the triangle's corners
    edge = far & (offset < D / 2 + 1.0)
    assert edge.sum() > 50
    dev = offset[edge]
    assert dev.max() - dev.min() < 0.05, (dev.min(), dev.max())
    # and it still runs no closer to the outline than the region's polygon allows
    assert shapely.contains_xy(region.polygon, pts[:, 0], pts[:, 1]).all()
