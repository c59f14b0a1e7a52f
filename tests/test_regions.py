import numpy as np
import pytest
import shapely
from hypothesis import given, settings, strategies as st

from conftest import ellipse_labels
from lasersteer import MaskError, regions_from_labels
from lasersteer.sim.shapes import random_blob, random_labels
import cv2


def test_ids_follow_reading_order_and_areas_match_pixels():
    labels = ellipse_labels((200, 300), [(200, 150, 40, 16, 0), (60, 40, 30, 12, 30), (150, 40, 30, 12, -20)])
    regs = regions_from_labels(labels)
    assert [r.id for r in regs] == [1, 2, 3]
    cy = [r.centroid[1] for r in regs]
    assert cy == sorted(cy)
    assert regs[0].centroid[0] < regs[1].centroid[0]  # same row: left first
    for r in regs:
        value = labels[int(round(r.centroid[1])), int(round(r.centroid[0]))]
        assert r.area_px == (labels == value).sum()
        assert r.polygon.area == pytest.approx(r.area_px, rel=0.02)


def test_touching_regions_with_different_values_are_separate_and_same_value_components_split():
    labels = np.zeros((60, 80), np.uint8)
    labels[10:30, 10:30] = 1
    labels[10:30, 30:50] = 2  # touches region 1
    labels[40:50, 60:70] = 1  # second component of value 1
    regs = regions_from_labels(labels)
    assert len(regs) == 3
    assert sorted(r.area_px for r in regs) == [100, 400, 400]


def test_principal_axis_of_an_ellipse_and_its_length_width():
    labels = ellipse_labels((200, 200), [(100, 100, 80, 20, 30)])
    (r,) = regions_from_labels(labels)
    u = r.axis
    assert abs(abs(u @ [np.cos(np.radians(30)), np.sin(np.radians(30))]) - 1) < 1e-3
    assert r.length_px == pytest.approx(80, abs=3)
    assert r.width_px == pytest.approx(20, abs=3)
    assert np.allclose(r.axes @ r.axes.T, np.eye(2))
    p = np.array([[120.0, 90.0]])
    assert np.allclose(r.from_pca(r.to_pca(p)), p)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), irregularity=st.floats(0.0, 0.6), radius=st.floats(6, 40))
def test_nodes_lie_on_the_contour_and_on_the_principal_axis(seed, irregularity, radius):
    rng = np.random.default_rng(seed)
    m = np.zeros((120, 120), np.uint8)
    blob = random_blob(rng, (60, 60), radius, irregularity=irregularity, elongation=rng.uniform(1, 3))
    cv2.fillPoly(m, [np.round(blob).astype(np.int32)], 1)
    for r in regions_from_labels(m):
        ring = shapely.LineString(np.vstack([r.contour, r.contour[:1]]))
        for node in r.nodes:
            assert ring.distance(shapely.Point(node)) < 1e-6
            # perpendicular distance to the axis line through p_c along u
            d = node - r.centroid
            off_axis = abs(d[0] * r.axis[1] - d[1] * r.axis[0])
            if off_axis > 1e-6:  # only the fallback for axis-missing shapes may be off the axis
                t = (r.contour - r.centroid) @ r.axis
                assert np.isclose((node - r.centroid) @ r.axis, t.min()) or np.isclose((node - r.centroid) @ r.axis, t.max())
        assert (r.nodes[1] - r.nodes[0]) @ r.axis >= 0  # node 2k-1 on the negative side


def test_border_touching_region_has_a_closed_contour_inside_the_image():
    labels = np.zeros((50, 50), np.uint8)
    labels[0:20, 0:15] = 1
    (r,) = regions_from_labels(labels)
    assert r.contour.min() >= 0
    assert r.area_px == 300
    assert r.polygon.area == pytest.approx(300, rel=1e-6)


def test_holes_are_kept_and_excluded_from_the_polygon():
    labels = np.zeros((60, 60), np.uint8)
    labels[10:50, 10:50] = 1
    labels[25:35, 25:35] = 0
    (r,) = regions_from_labels(labels)
    assert len(r.holes) == 1
    assert r.area_px == 1600 - 100
    assert r.polygon.area == pytest.approx(1500, abs=2)  # 8-connected hole corners are chamfered
    assert not r.polygon.contains(shapely.Point(30, 30))


def test_single_pixel_and_one_pixel_wide_line():
    labels = np.zeros((40, 40), np.uint8)
    labels[5, 5] = 1
    labels[20, 5:35] = 2
    regs = regions_from_labels(labels)
    dot = next(r for r in regs if r.area_px == 1)
    line = next(r for r in regs if r.area_px == 30)
    assert np.allclose(dot.nodes, [[5, 5], [5, 5]])
    assert line.width_px == pytest.approx(0)
    assert line.length_px == pytest.approx(29)
    assert np.allclose(sorted(line.nodes[:, 0]), [5, 34])
    assert line.polygon.area == pytest.approx(30, rel=1e-6)


@pytest.mark.parametrize("labels, match", [
    (np.zeros((10, 10), np.uint8), "empty"),
    (np.ones((10, 10), np.uint8), "all foreground"),
    (np.zeros((0, 10), np.uint8), "non-empty 2-D"),
    (np.zeros((4, 4, 3), np.uint8), "non-empty 2-D"),
    (np.full((4, 4), 0.5), "integer"),
])
def test_bad_masks_raise_mask_error(labels, match):
    with pytest.raises(MaskError, match=match):
        regions_from_labels(labels)


def test_random_labels_are_reproducible():
    a = random_labels(np.random.default_rng(7), (200, 200), 3)
    b = random_labels(np.random.default_rng(7), (200, 200), 3)
    assert np.array_equal(a, b) and a.max() == 3
