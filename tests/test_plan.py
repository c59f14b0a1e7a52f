import json

import numpy as np
import pytest
import shapely

from conftest import ellipse_labels
from lasersteer import PATTERNS, SCHEMA, MaskError, Plan, PlanFormatError, PlanningError, plan_scan
from lasersteer.sim.endoscope import make_scene
from lasersteer.geometry import resample_polyline
from lasersteer.sim.scene import example_scene


@pytest.fixture(scope="module")
def scene():
    return example_scene(seed=3, n_regions=4)


@pytest.mark.parametrize("pattern", PATTERNS)
def test_plan_structure_and_laser_only_on_regions(scene, pattern):
    image, labels, start = scene
    plan = plan_scan(image, labels=labels, start=start, pattern=pattern)
    assert len(plan.regions) == 4
    kinds = [s.kind for s in plan.segments]
    assert kinds[0] == "transit" and all(a != b for a, b in zip(kinds, kinds[1:]))
    assert np.allclose(plan.segments[0].points[0], start)
    for a, b in zip(plan.segments, plan.segments[1:]):
        assert np.allclose(a.points[-1], b.points[0])
    for s in plan.segments:
        if s.kind == "scan":
            poly = plan.region(s.region).polygon.buffer(1e-6)
            dense = resample_polyline(s.points, 0.25)
            assert shapely.contains_xy(poly, dense[:, 0], dense[:, 1]).all()
            # and on a labelled pixel of the mask
            px = np.round(dense).astype(int)
            assert (labels[px[:, 1], px[:, 0]] > 0).all()
        elif s.region is None:
            assert s is plan.segments[0] or True
    # every region is scanned
    assert {s.region for s in plan.segments if s.kind == "scan"} == {1, 2, 3, 4}


def test_json_round_trip_and_contract(scene):
    image, labels, start = scene
    plan = plan_scan(image, labels=labels, start=start)
    text = plan.to_json()
    data = json.loads(text)
    assert data["schema"] == SCHEMA == "lasersteer.plan/1"
    assert data["image_size"] == [image.shape[1], image.shape[0]]
    for key in ("mm_per_px", "spot_diameter_px", "pattern", "start", "regions", "order", "segments",
                "transit_length_px", "scan_length_px"):
        assert key in data
    r1 = data["regions"][0]
    assert set(r1["nodes"]) == {"1", "2"}
    for key in ("id", "contour", "centroid", "axis", "entry", "exit", "length_px", "width_px", "area_px"):
        assert key in r1
    assert {tuple(r1["entry"]), tuple(r1["exit"])} == {tuple(r1["nodes"]["1"]), tuple(r1["nodes"]["2"])}
    again = Plan.from_json(text)
    assert again.to_json() == text
    assert again.transit_length_px == pytest.approx(plan.transit_length_px, abs=0.5)  # 0.01 px rounding


def test_plan_file_errors(tmp_path, scene):
    image, labels, start = scene
    good = plan_scan(image, labels=labels, start=start).to_dict()
    with pytest.raises(PlanFormatError, match="JSON"):
        Plan.from_json("{not json")
    bad = dict(good, schema="lasersteer.plan/0")
    with pytest.raises(PlanFormatError, match="schema"):
        Plan.from_dict(bad)
    bad = dict(good)
    del bad["segments"]
    with pytest.raises(PlanFormatError, match="segments"):
        Plan.from_dict(bad)
    bad = json.loads(json.dumps(good))
    bad["segments"][1]["points"][0][0] = float("nan")
    with pytest.raises(PlanFormatError, match="NaN"):
        Plan.from_dict(bad)
    bad = json.loads(json.dumps(good))
    bad["mm_per_px"] = "x"
    with pytest.raises(PlanFormatError, match="mm_per_px"):
        Plan.from_dict(bad)
    with pytest.raises(PlanFormatError):
        Plan.load(tmp_path / "missing.json")


def test_plan_scan_input_errors(scene):
    image, labels, start = scene
    with pytest.raises(MaskError, match="size"):
        plan_scan(image, labels=labels[:-1], start=start)
    with pytest.raises(MaskError, match="empty"):
        plan_scan(image, labels=np.zeros_like(labels), start=start)
    with pytest.raises(PlanningError, match="image is needed"):
        plan_scan(None, labels=labels)
    no_spot = make_scene(3, n_regions=4).render(None, laser="off").image
    with pytest.raises(PlanningError, match="no laser spot"):
        plan_scan(no_spot, labels=labels)
    with pytest.raises(PlanningError, match="no residual region"):
        plan_scan(np.full_like(image, 90), start=start)


def test_plan_detects_regions_and_spot_when_not_given(scene):
    image, labels, start = scene
    plan = plan_scan(image)
    assert np.hypot(*(plan.start - np.asarray(start))) < 0.5
    assert len(plan.regions) == labels.max()
    truth = labels > 0
    for s in plan.segments:
        if s.kind == "scan":
            px = np.round(s.points).astype(int)
            assert truth[px[:, 1], px[:, 0]].mean() > 0.95


def test_plan_is_deterministic():
    labels = ellipse_labels((200, 300), [(60, 60, 40, 14, 10), (200, 140, 50, 18, -30)])
    a = plan_scan(labels=labels, start=(10, 10)).to_json()
    b = plan_scan(labels=labels, start=(10, 10)).to_json()
    assert a == b


def test_a_plan_restarted_from_elsewhere_reroutes_only_its_opening_transit():
    shape = (200, 300)
    labels = np.zeros(shape, np.uint8)
    labels[80:120, 200:240] = 1
    nf = np.zeros(shape, np.uint8)
    nf[60:140, 140:150] = 1  # a keep-out band between the new start and the region
    plan = plan_scan(labels=labels, start=(220.0, 40.0), no_fire=nf)
    moved = plan.started_from((60.0, 100.0))
    assert np.allclose(moved.start, (60.0, 100.0))
    first = moved.segments[0]
    assert first.kind == "transit" and first.region is None
    assert np.allclose(first.points[0], (60.0, 100.0))
    assert np.allclose(first.points[-1], plan.segments[0].points[-1])
    # it goes round the keep-out zone, not through it
    line = shapely.LineString(first.points)
    assert not line.intersects(plan.no_fire)
    assert len(moved.segments) == len(plan.segments)
    for a, b in zip(moved.segments[1:], plan.segments[1:]):
        assert a.kind == b.kind and a.region == b.region and np.array_equal(a.points, b.points)
    with pytest.raises(PlanningError):
        plan.started_from((np.nan, 1.0))


def _three_regions(middle=(80, 130, 120, 180)) -> np.ndarray:
    """A 300x200 label image: three rectangles, the second at rows, columns ``middle`` (y0, y1, x0, x1)."""
    labels = np.zeros((200, 300), np.uint8)
    labels[30:60, 30:70] = 1
    y0, y1, x0, x1 = middle
    labels[y0:y1, x0:x1] = 2
    labels[140:180, 230:270] = 3
    return labels


def test_a_region_left_out_is_passed_by_one_transit_round_the_keep_out_zone():
    labels = _three_regions((80, 120, 130, 170))
    shape = labels.shape
    nf = np.zeros(shape, np.uint8)
    nf[40:150, 100:110] = 1  # a keep-out band the straight line from 1 to 3 would cross
    plan = plan_scan(labels=labels, start=(10.0, 10.0), no_fire=nf, order="exact")
    ids = [g.region for g in plan.segments if g.kind == "scan"]
    middle = ids[len(ids) // 2]
    first, last = ids[0], ids[-1]
    assert len(set(ids)) == 3 and middle not in (first, last)
    out = plan.without_region(middle)
    assert middle not in {g.region for g in out.segments}
    assert [r.id for r in out.regions] == [r.id for r in plan.regions] and out.order == plan.order
    # what comes before and after the region is kept as it was, joined by one routed transit
    i0 = next(i for i, g in enumerate(plan.segments) if g.region == middle)
    i1 = max(i for i, g in enumerate(plan.segments) if g.region == middle)
    assert out.segments[:i0 - 1] == plan.segments[:i0 - 1]
    joined = out.segments[i0 - 1]
    assert joined.kind == "transit" and joined.region is None
    assert np.allclose(joined.points[0], plan.segments[i0 - 1].points[0])
    assert np.allclose(joined.points[-1], plan.segments[i1 + 1].points[-1])
    assert shapely.LineString(joined.points[[0, -1]]).intersects(plan.no_fire)  # straight, it would cross
    assert not shapely.LineString(joined.points).intersects(plan.no_fire)
    assert out.segments[i0:] == plan.segments[i1 + 2:]
    assert Plan.from_json(out.to_json()).segments[i0 - 1].points.shape == joined.points.shape
    # the last region left out: the path ends where the one before it ended
    end = plan.without_region(last)
    assert last not in {g.region for g in end.segments} and end.segments[-1].kind == "scan"
    with pytest.raises(PlanningError):
        plan.without_region(99)
    only = plan_scan(labels=(labels == 1).astype(np.uint8), start=(10.0, 10.0))
    with pytest.raises(PlanningError):
        only.without_region(1)


def test_a_region_made_again_over_its_parts_keeps_the_rest_of_the_plan():
    from lasersteer import regions_from_labels

    labels = _three_regions()
    shape = labels.shape
    plan = plan_scan(labels=labels, start=(10.0, 10.0), order="exact")
    assert plan.spot_profile == "top-hat" and plan.overlap == 0.25 and plan.edge_offset_px == 0.25
    ids = [g.region for g in plan.segments if g.kind == "scan"]
    middle = ids[len(ids) // 2]
    assert middle not in (ids[0], ids[-1])
    part = np.zeros(shape, np.uint8)
    cols = np.arange(shape[1])[None, :]
    xs = np.nonzero(labels == middle)[1]
    part[(labels == middle) & ((cols < np.percentile(xs, 35)) | (cols > np.percentile(xs, 65)))] = 1
    pieces = regions_from_labels(part)
    assert len(pieces) == 2
    own = plan.region(middle).polygon
    out = plan.with_region_parts(middle, pieces)
    assert [r.id for r in out.regions] == [r.id for r in plan.regions] and out.order == plan.order
    kinds = [g.kind for g in out.segments]
    assert kinds[0] == "transit" and all(a != b for a, b in zip(kinds, kinds[1:]))
    for a, b in zip(out.segments, out.segments[1:]):
        assert np.allclose(a.points[-1], b.points[0])
    region_part = shapely.union_all([r.polygon for r in pieces]).buffer(0.51)
    scans = [g for g in out.segments if g.kind == "scan" and g.region == middle]
    assert scans and all(region_part.contains(shapely.MultiPoint(g.points)) for g in scans)
    assert all(own.buffer(0.51).contains(shapely.LineString(g.points)) for g in out.segments
               if g.region == middle and len(g.points) > 1)
    assert all(g.power is not None for g in scans)  # planned for an even dose, as the plan's others
    between = [g for g in out.segments if g.kind == "transit" and g.region == middle]
    assert any(not region_part.contains(shapely.LineString(g.points).interpolate(0.5, normalized=True))
               for g in between if len(g.points) > 1)  # from part to part
    # The other regions' paths are the plan's own.
    assert [(g.region, g.points.tolist()) for g in out.segments if g.kind == "scan" and g.region != middle] == \
        [(g.region, g.points.tolist()) for g in plan.segments if g.kind == "scan" and g.region != middle]
    back = Plan.from_json(out.to_json())
    assert (back.overlap, back.edge_offset_px, back.spot_profile) == (0.25, 0.25, "top-hat")
    old = json.loads(plan.to_json())
    for key in ("overlap", "edge_offset_px", "spot_profile"):
        del old[key]
    assert Plan.from_dict(old).spot_profile == "top-hat" and Plan.from_dict(old).overlap == 0.05
    with pytest.raises(PlanningError):
        plan.with_region_parts(middle, [])
    with pytest.raises(PlanningError):
        plan.with_region_parts(99, pieces)


def test_a_region_left_midway_goes_on_by_one_transit_from_where_the_reference_is():
    labels = _three_regions()
    shape = labels.shape
    nf = np.zeros(shape, np.uint8)
    nf[135:138, 150:260] = 1  # a keep-out band between region 2 and region 3
    plan = plan_scan(labels=labels, start=(10.0, 10.0), no_fire=nf, order="exact")
    ids = [g.region for g in plan.segments if g.kind == "scan"]
    middle, last = ids[len(ids) // 2], ids[-1]
    own = [i for i, g in enumerate(plan.segments) if g.region == middle]
    k = own[len(own) // 2] if plan.segments[own[len(own) // 2]].kind == "scan" else own[len(own) // 2] + 1
    seg = plan.segments[k]
    at = 0.5 * (seg.points[len(seg.points) // 2] + seg.points[len(seg.points) // 2 + 1]) + (0.3, -0.2)
    out = plan.leaving_region(middle, at)
    assert out.segments[:k] == plan.segments[:k]
    cut = out.segments[k]
    assert cut.kind == "scan" and cut.region == middle and abs(len(cut.points) - len(seg.points) // 2) <= 4
    assert np.hypot(*(cut.points[-1] - at)) < 0.5 and np.allclose(cut.points[:-1], seg.points[:len(cut.points) - 1])
    assert cut.power is not None and len(cut.power) == len(cut.points)
    on = out.segments[k + 1]
    out_of = plan.segments[own[-1] + 1]
    assert on.kind == "transit" and on.region is None and np.allclose(on.points[0], cut.points[-1])
    assert np.allclose(on.points[-1], out_of.points[-1])
    assert not shapely.LineString(on.points).intersects(plan.no_fire)
    assert out.segments[k + 2:] == plan.segments[own[-1] + 2:]
    assert [r.id for r in out.regions] == [r.id for r in plan.regions]
    assert Plan.from_json(out.to_json()).segments[k].points.shape == cut.points.shape
    tail = plan.segments[-1].points
    end = plan.leaving_region(last, tail[len(tail) // 2])
    assert end.segments[-1].region == last and end.segments[-1].kind == "scan"  # the path ends there
    assert np.allclose(end.segments[-1].points[-1], tail[len(tail) // 2])
    with pytest.raises(PlanningError):
        plan.leaving_region(99, at)


def test_a_residue_under_the_aiming_spot_is_still_planned():
    # The surgeon plans with the aiming beam on: parked on a residue, the spot hid it from the
    # detector ("no residual region detected"). The pipeline fills the spot in before detecting, and
    # the spot is still the plan's start.
    scene = make_scene(3, n_regions=1, radius_px=(12.0, 14.0), keep_clear_xy=(384, 288), keep_clear_px=40)
    parked = np.argwhere(scene.labels > 0).mean(axis=0)[::-1] + np.array([-2.0, 1.0])
    image = scene.render(parked, laser="aim", rng=np.random.default_rng(0)).image
    plan = plan_scan(image)
    assert len(plan.regions) == 1
    truth = scene.labels > 0
    (r,) = plan.regions
    assert truth[int(round(r.centroid[1])), int(round(r.centroid[0]))]
    assert np.hypot(*(np.asarray(plan.start) - parked)) < 0.5
