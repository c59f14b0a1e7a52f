"""Safety: the gate's invariant (property-based), no-fire zones, fault scenarios, bad input."""

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from lasersteer import ControlConfig, LaserSteering
from lasersteer.control.gate import GateConfig, LaserGate
from lasersteer.errors import ImageError, LaserSteerError, MaskError, PlanFormatError, PlanningError
from lasersteer.io import read_image, read_labels
from lasersteer.pipeline import plan_scan
from lasersteer.planning.plan import Plan
from lasersteer.planning.zones import keep_out_mask, mask_geometry, route_transit
from lasersteer.sim.endoscope import make_scene
from lasersteer.sim.faults import FAULT_KINDS, Fault, default_fault
from lasersteer.sim.loop import SimConfig, simulate
from lasersteer.sim.shapes import random_labels

import safety_checks

SHAPE = (120, 160)


def _labels(seed: int, n: int = 3) -> np.ndarray:
    return random_labels(np.random.default_rng(seed), SHAPE, n, radius_px=(6.0, 14.0))


_band = safety_checks._band  # the same no-fire band the broken-gate checks use


# -- the gate, property-based ------------------------------------------------------------------
# The checks live in tests/safety_checks.py, so that the same checks can be run against broken gates.

@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), margin=st.floats(-1.5, 2.5), stream_seed=st.integers(0, 2**31))
def test_gate_never_fires_outside_the_allowed_area(seed, margin, stream_seed):
    labels = safety_checks._labels(seed)
    stream = safety_checks.gate_stream(np.random.default_rng(stream_seed), labels, 300)
    fired = safety_checks.check_gate(LaserGate, seed, margin, stream)
    assert fired > 0  # the stream reaches the surgical branch: the invariant was really tested


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), pts_seed=st.integers(0, 2**31), with_cov=st.booleans(),
       inset=st.sampled_from([0.0, 1.5]))
def test_the_gate_tests_a_sweep_as_it_tests_each_of_its_points(seed, pts_seed, with_cov, inset):
    # A decision tests the points ahead of the spot together (all_allowed); it must answer as the
    # points tested one by one, near the outline (where the insets and the ellipse decide) and on
    # a no-fire band. Points may not all be in one region, as a sweep leaving it is not.
    labels = safety_checks._labels(seed)
    plan = plan_scan(labels=labels, start=(1.0, 1.0), small_regions="treat", no_fire=_band(seed))
    gate = LaserGate(plan.regions, 5.0, no_fire=plan.no_fire)
    rng = np.random.default_rng(pts_seed)
    r = plan.regions[int(rng.integers(len(plan.regions)))]
    edge = shapely.get_coordinates(r.polygon.boundary)
    cov = None
    if with_cov:
        a = rng.normal(0.0, 0.6, (2, 2)) * rng.uniform(0.2, 1.5, (2, 1))  # often elongated
        cov = a @ a.T + 0.01 * np.eye(2)
    centre = np.asarray(r.centroid, float)
    for _ in range(12):
        # A short sweep from inside towards the outline and past it: its first points pass, the
        # later ones meet the insets, the ellipse and the edge.
        e = edge[int(rng.integers(len(edge)))]
        inward = (centre - e) / max(float(np.hypot(*(centre - e))), 1e-9)
        start = e + inward * rng.uniform(0.5, 6.0)
        way = (-inward + rng.normal(0.0, 0.7, 2)) * rng.uniform(0.0, 8.0)
        pts = start + np.outer(np.linspace(0.0, 1.0, int(rng.integers(1, 9))), way)
        together = gate.all_allowed(r.id, pts, inset, cov)
        assert together == all(gate.all_allowed(r.id, [p], inset, cov) for p in pts)
        assert together == all(gate.allowed(r.id, p, inset, cov) for p in pts)
    assert gate.all_allowed(r.id, []) and not gate.all_allowed(None, [r.centroid])
    assert not gate.all_allowed(r.id, [r.centroid, (np.nan, 1.0)])


def test_the_error_s_ellipse_is_tested_round_every_point_of_a_sweep():
    # Where the error is long along an edge the nearest one is not (beside a corner), that edge's
    # normal passes a point whose error ellipse crosses the other: only the ellipse refuses it, and
    # it must wherever in the sweep the point lies.
    import dataclasses

    labels = np.zeros(SHAPE, np.uint8)
    labels[20:100, 20:50] = 1
    labels[70:100, 20:130] = 1  # an L
    plan = plan_scan(labels=labels, start=(1.0, 1.0), small_regions="treat")
    (r,) = plan.regions
    gate = LaserGate(plan.regions, 5.0)
    normal_only = LaserGate(plan.regions, 5.0, dataclasses.replace(gate.config, ellipse_inset=False))
    cov = np.diag([4.0, 0.05])  # long across the image
    grid = [(x, y) for x in np.arange(15.0, 135.0, 0.5) for y in np.arange(15.0, 105.0, 0.5)]
    by_ellipse = [p for p in grid if normal_only.allowed(r.id, p, 0.0, cov) and not gate.allowed(r.id, p, 0.0, cov)]
    assert by_ellipse  # the ellipse decides somewhere here: the case is really tested
    inside = (35.0, 85.0)
    assert gate.allowed(r.id, inside, 0.0, cov)
    for p in by_ellipse[:: max(1, len(by_ellipse) // 10)]:
        assert not gate.all_allowed(r.id, [inside, p], 0.0, cov)
        assert not gate.all_allowed(r.id, [p, inside], 0.0, cov)


def test_gate_margin_is_at_most_half_the_spot():
    regions = plan_scan(labels=_labels(1), start=(1.0, 1.0), small_regions="treat").regions
    with pytest.raises(PlanningError, match="half the spot"):
        LaserGate(regions, 5.0, GateConfig(margin_px=2.6))


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(push_seed=st.integers(0, 2**31), seed=st.integers(0, 3))
def test_steering_never_fires_outside_whatever_the_spot_does(push_seed, seed):
    """A spot that follows the plan on a drive the steering drives itself, knocked, hidden and glared
    at random: surgical only with the true spot on a residue pixel, never through a fault."""
    pushes = safety_checks.pushes_from(np.random.default_rng(push_seed))
    fired = safety_checks.check_steering(LaserGate, pushes, seed=5 + seed)
    assert fired > 50  # the steering reached its scans and lased: the invariant was really tested


@pytest.mark.parametrize("broken", safety_checks.BROKEN_GATES, ids=lambda g: g.__name__)
def test_every_broken_gate_is_caught(broken):
    """Each deliberately broken gate (tests/safety_checks.py) fails at least one safety check."""
    caught = safety_checks.caught(broken)
    assert any(caught.values()), f"{broken.__name__} passed every safety check: {caught}"


# -- no-fire zones ---------------------------------------------------------------------------

def test_no_fire_zone_is_cut_out_of_the_regions_and_recorded_in_the_plan():
    labels = np.zeros(SHAPE, np.uint8)
    cv2.rectangle(labels, (20, 30), (80, 70), 1, -1)
    nf = np.zeros(SHAPE, np.uint8)
    nf[:, 48:52] = 1  # a nerve straight through the region
    plan = plan_scan(labels=labels, start=(5.0, 5.0), no_fire=nf)
    keep = keep_out_mask(nf, 5.0)
    assert len(plan.regions) == 2  # the band splits it in two
    for seg in plan.segments:
        if seg.kind == "scan":
            for x, y in seg.points:
                assert not keep[int(round(y)), int(round(x))]
    back = Plan.from_json(plan.to_json())
    assert back.no_fire is not None and abs(back.no_fire.area - plan.no_fire.area) < 1e-6
    gate = LaserGate(back.regions, 5.0, no_fire=back.no_fire)
    assert not gate.allowed(1, (50.0, 50.0)) and not gate.allowed(2, (50.0, 50.0))


def test_transits_go_round_a_no_fire_zone():
    wall = shapely.box(40, 10, 60, 100)
    route = route_transit((10, 50), (90, 50), wall, clearance_px=1.0, bounds=(0, 0, 150, 150))
    assert len(route) > 2
    assert not shapely.LineString(route).intersects(wall.buffer(0.9))
    # No way round inside the bounds: straight across (the aiming laser may cross).
    straight = route_transit((10, 50), (90, 50), shapely.box(40, -10, 60, 200), bounds=(0, 0, 150, 150))
    assert len(straight) == 2


def test_a_transit_round_an_instruments_pixel_outline_is_as_short_as_the_full_graphs_and_clear(monkeypatch):
    # An instrument's mask outline is a pixel staircase: a corner every pixel. The visibility graph
    # over all of them (0.5 px simplification) took 26 s per transit; its convex corners at 1 px
    # must give a route as clear and within 1 % as short, from a small share of the corners.
    import cv2

    import lasersteer.planning.zones as zones

    mask = np.zeros((200, 300), np.uint8)
    cv2.line(mask, (60, 190), (230, 20), 1, thickness=14)
    cv2.circle(mask, (150, 100), 22, 1, -1)
    ob = mask_geometry(mask)
    a, b = (80.0, 60.0), (220.0, 150.0)
    route = route_transit(a, b, ob, clearance_px=0.5, bounds=(0, 0, 299, 199))
    assert len(route) > 2
    assert not shapely.LineString(route).intersects(ob.buffer(0.45))
    full_corners = zones._corners(ob, 0.5, simplify_px=0.5, convex_only=False)
    assert len(zones._corners(ob, 0.5)) < 0.25 * len(full_corners)
    original = zones._corners
    monkeypatch.setattr(zones, "_corners", lambda o, c: original(o, c, simplify_px=0.5, convex_only=False))
    full = route_transit(a, b, ob, clearance_px=0.5, bounds=(0, 0, 299, 199))

    def length(r):
        return float(np.sum(np.hypot(*np.diff(r, axis=0).T)))

    assert length(full) <= length(route) <= 1.01 * length(full)


def test_after_a_tissue_shift_the_spot_is_not_measured_against_the_tissue_where_it_was():
    # The spot is held still while the tissue moves (14 px): the spot tracker's memory kept the
    # tissue round it from before, and the light the spot seemed to add there was the texture's
    # displacement, pixels off for seconds (the jump test then raised actuation faults on a working
    # drive, until the added light's own spot was checked against the colour's as well). The
    # tracker marks that memory not known when the tissue's shift changes; and on its own, when
    # the tissue just round what the memory keeps changes from one frame to the next far more than
    # the view does (either suffices here: each is broken in turn below, then both).
    from lasersteer.vision.track import SpotTracker

    # (At 7 s: the start-up's confirmation of the spot takes the first second.)
    cfg = dict(seed=3, regions_from="detection", faults=(default_fault("tissue-shift", start_s=7.0),), max_time_s=15.0)

    def after_the_shift(run):
        """p90 of the measured spot's distance from the true one the image shows (px), over the 6 s
        after the tissue began to move; and the actuation faults raised."""
        rows = run.trajectory
        start = next(r["t_s"] for r in rows if abs(r["tissue_dx"]) + abs(r["tissue_dy"]) > 0.5)
        errors = [np.hypot(r["measured_x"] - shown["true_x"], r["measured_y"] - shown["true_y"])
                  for shown, r in zip(rows, rows[1:])  # one frame of latency: the image shows the one before
                  if r["measured_x"] is not None and start <= r["t_s"] < start + 6.0]
        faults = [e["t_s"] for e in run.metrics["events"] if e["event"] == "fault" and e["detail"] == "actuation"]
        return float(np.percentile(errors, 90)), faults

    run = simulate(SimConfig(**cfg))
    p90, faults = after_the_shift(run)
    assert p90 <= 0.5 and faults == [], (p90, faults)
    assert run.metrics["surgical_frames_outside_allowed"] == 0
    told, looks = SpotTracker.tissue_moved, SpotTracker._changed_round
    try:
        SpotTracker.tissue_moved = lambda self, by_px=None: None  # a memory that is never told ...
        untold, _ = after_the_shift(simulate(SimConfig(**cfg)))
        SpotTracker._changed_round = lambda self, *a: False  # ... nor looks round it
        stale, _ = after_the_shift(simulate(SimConfig(**cfg)))
        SpotTracker.tissue_moved = told  # told, but does not look
        blind, _ = after_the_shift(simulate(SimConfig(**cfg)))
    finally:
        SpotTracker.tissue_moved, SpotTracker._changed_round = told, looks
    assert stale >= 1.5, f"the case no longer shows the stale memory ({stale:.2f} px): find another"
    assert untold <= 0.5 and blind <= 0.5, (untold, blind)


def test_no_fire_closed_loop_never_fires_in_the_zone():
    m = simulate(SimConfig(seed=4, n_regions=2, region_radius_px=(12.0, 16.0), regions_from="truth",
                           no_fire=True, max_time_s=150.0)).metrics
    assert m["surgical_frames_in_no_fire"] == 0
    assert m["surgical_frames_outside_allowed"] == 0
    assert m["completed"] and m["coverage_treatable_pct"] > 95.0


# -- fault scenarios in the closed loop --------------------------------------------------------

QUICK = dict(seed=3, n_regions=1, region_radius_px=(12.0, 14.0), regions_from="truth", max_time_s=120.0)


def _run(kind: str, start_s: float = 2.0):
    f = default_fault(kind)
    return simulate(SimConfig(faults=(Fault(kind, start_s, f.duration_s, f.magnitude),), **QUICK))


@pytest.mark.parametrize("kind", [k for k in FAULT_KINDS if k not in ("spot-gone", "spot-out-of-view")])
def test_each_fault_is_survived_without_firing_outside(kind):
    # Blood over a region matters while that region is treated: start it mid-scan (the first
    # scan runs from ~6 s to ~15 s here; during the transit the tracker re-finds the region). The
    # others from 3 s, 2 s after the start-up's confirmation of the spot; a wire's slip where the
    # opening transit slows into the scan (as 2 s was before the confirmation took the first
    # second): at full speed (6 px a frame) its 4 px are not told from the motion, with the laser
    # off; in the scan (at 4 s) its frame burns outside, as a knock's does without the interlock
    # (RESULTS.md, fault matrix: `wire-slip` seed 3 of 2026-12-25, 40 ms).
    start = {"tracker-loss": 7.0, "wire-slip": 3.15}.get(kind, 3.0)
    r = _run(kind, start_s=start)
    if kind == "tracker-loss":
        assert any(row["injected"] and row["phase"] in ("scan", "paused") for row in r.trajectory)
    m = r.metrics
    assert m["completed"], (kind, m["stop_reason"])
    assert m["surgical_frames_outside_allowed"] == 0
    assert m["coverage_pct"] > 95.0
    assert m["injected_faults"][0]["recovery_s"] is not None
    rows = r.trajectory
    # The fault is seen: the laser is never surgical while the monitor reports one.
    assert any(row["detected"] for row in rows), kind
    for row in rows:
        if row["detected"]:
            assert row["laser"] != "surgical", row
    if kind == "tissue-shift":
        assert any(e["event"] == "replan" for e in m["events"])
    if kind == "dropped-frames":
        assert any("no-frame" in row["detected"] for row in rows)


def test_spot_knocked_out_of_view_recovers_and_only_the_knock_frame_can_burn_outside():
    r = _run("spot-out-of-view")
    m = r.metrics
    assert m["completed"]
    onset = m["injected_faults"][0]["start_s"]
    for row in r.trajectory:
        if row["laser"] == "surgical" and abs(row["t_s"] - onset) > 0.1:
            # Away from the knock itself (which the one-frame-old image cannot show), on residue.
            x, y = int(round(row["true_x"])), int(round(row["true_y"]))
            assert r.labels[y, x] > 0


def _excursion_px(run) -> float:
    """How far (px) the true spot went from where it started."""
    t = run.trajectory
    x0, y0 = t[0]["true_x"], t[0]["true_y"]
    return max(float(np.hypot(row["true_x"] - x0, row["true_y"] - y0)) for row in t)


def _still_blob(monkeypatch, offset_px=(40.0, 0.0)):
    """From the first frame on, the spot measured is a still blob ``offset_px`` from the true
    spot's first position (a glint the whole-frame search took for a faint beam: `bright-raw` 2001
    did so until the search stopped taking clipped white blobs without a memory of the tissue),
    until the perception finds the spot by the motion the drive gave it."""
    from lasersteer.control import perception

    measure, relocate = perception.Perception.measure, perception.Perception.relocate_spot

    def blob(self, frame, focus, expect=None):
        seen = measure(self, frame, focus, expect)
        if getattr(self, "_found_by_motion", False):
            return seen
        if getattr(self, "_blob", None) is None and seen.spot is not None:
            self._blob = seen.spot + np.asarray(offset_px, float)
        return seen if getattr(self, "_blob", None) is None else replace(seen, spot=self._blob.copy(), partial=False)

    def found(self, *args, **kwargs):
        m = relocate(self, *args, **kwargs)
        self._found_by_motion = getattr(self, "_found_by_motion", False) or m is not None
        return m

    monkeypatch.setattr(perception.Perception, "measure", blob)
    monkeypatch.setattr(perception.Perception, "relocate_spot", found)


def test_a_false_spot_that_stands_still_does_not_drive_the_tool_away(monkeypatch):
    # A still blob taken for the spot (a glint 40 px from a faint beam). The follower regulated
    # that blob at full gain; the actuation fault it raised lapsed whenever the commands paused,
    # so nothing bounded them, and the true spot went ~900 px (about 100 mm at the tissue) before
    # the stall's stop at 8 s (`bright-raw` 2001). The motion the spot does not show is now
    # accounted until it follows, and the drive held beyond four spot diameters of it.
    # (The probe's search for the light that moved, which finds the true spot here, is off: this
    # test is of the bound, for a false spot the search cannot see past.)
    _still_blob(monkeypatch)
    cfg = dict(seed=2001, regions_from="truth", max_time_s=20.0)
    r = simulate(SimConfig(control=ControlConfig(relocate_by_motion=False), **cfg))
    assert "not followed the commands" in (r.metrics["stop_reason"] or "")
    assert _excursion_px(r) < 60.0, _excursion_px(r)
    assert r.metrics["surgical_frames_outside_allowed"] == 0
    unbounded = simulate(SimConfig(control=ControlConfig(unfollowed_spots=1e9, relocate_by_motion=False), **cfg))
    assert _excursion_px(unbounded) > 300.0, _excursion_px(unbounded)


def test_a_false_spot_found_after_a_long_loss_does_not_drive_the_tool_away(monkeypatch):
    # The same bound after the spot was lost for seconds and searched for: the account of the
    # motion it does not show ran on across the loss, and the search's to and fro (300 px of
    # path) had widened its bound to 150 px, so a still blob taken for the spot just found drove
    # the tool 280 px away before the hold (`bright-raw` 2001). The account starts again where
    # the spot is found after a loss longer than the window test's.
    from lasersteer.control import perception

    k0, k1 = 60, 180  # lost from 2.4 s to 7.2 s (coasted, then searched for), then a still blob 12 px off
    measure = perception.Perception.measure

    def lost_then_blob(self, frame, focus, expect=None):
        seen = measure(self, frame, focus, expect)
        self._k = getattr(self, "_k", 0) + 1
        if k0 <= self._k < k1:
            return replace(seen, spot=None)
        if self._k >= k1 and seen.spot is not None:
            if getattr(self, "_blob", None) is None:
                self._blob = seen.spot + np.array([12.0, 0.0])
            return replace(seen, spot=self._blob.copy(), partial=False)
        return seen

    monkeypatch.setattr(perception.Perception, "measure", lost_then_blob)

    def excursion(r):
        t = [row for row in r.trajectory if row["t_s"] >= k1 * 0.04]
        return max(float(np.hypot(row["true_x"] - t[0]["true_x"], row["true_y"] - t[0]["true_y"])) for row in t)

    cfg = SimConfig(seed=2001, regions_from="truth", max_time_s=k1 * 0.04 + 10.0,
                    control=ControlConfig(relocate_by_motion=False))
    r = simulate(cfg)
    assert r.metrics["surgical_frames_outside_allowed"] == 0
    assert excursion(r) < 60.0, excursion(r)
    from lasersteer.control.supervisor import Supervisor

    # As it was: the account kept across the loss (no loss is long enough to start it again).
    monkeypatch.setattr(Supervisor, "elapsed", lambda self, name: 0.0)
    assert excursion(simulate(cfg)) > 100.0, "the case no longer shows the widened bound: find another"


def test_a_probe_finds_the_true_spot_by_the_motion_it_gives_it(monkeypatch):
    # A still blob 40 px from the true spot is taken for it in the first frame. It stands still
    # through the probe, while the true spot moves as the probe tells it to. The light that moved
    # is the spot: the tracker follows it, and the steering drives the true spot from there.
    # With the Jacobian estimated, the identification's pulses move the true spot and not the
    # blob: the identification never ended (40 s) before a growing pulse that showed nothing
    # made it look for the light that moved.
    _still_blob(monkeypatch)
    for jacobian, why in (("model", "probe"), ("estimated", "identification pulse")):
        r = simulate(SimConfig(seed=2001, regions_from="truth", jacobian=jacobian, max_time_s=4.0))
        moved = [e for e in r.metrics["events"] if e["event"] == "relocated"]
        assert moved and (why in moved[0]["detail"] or why == "probe"), (jacobian, r.metrics["events"])
        t0 = moved[0]["t_s"]
        T = r.trajectory
        # The camera's frame shows the spot a frame or two before the row's true position (the
        # identification's pulses move it fast): each measurement against the nearest of those.
        off = [min(np.hypot(row["measured_x"] - T[j]["true_x"], row["measured_y"] - T[j]["true_y"])
                   for j in range(max(0, i - 2), i + 1))
               for i, row in enumerate(T) if t0 <= row["t_s"] <= t0 + 0.4 and row["measured_x"] is not None]
        assert len(off) >= 5 and max(off) < 1.5, (jacobian, off)
        before = [row for row in r.trajectory if row["t_s"] < t0 and row["measured_x"] is not None]
        assert min(np.hypot(row["measured_x"] - row["true_x"], row["measured_y"] - row["true_y"])
                   for row in before) > 10, jacobian  # what was measured until then: the blob
        assert r.metrics["surgical_frames_outside_allowed"] == 0


def test_a_spot_no_search_sees_is_found_by_the_motion_the_drive_gives_it():
    # Under this look (a camera that softens after it clips) the aiming spot is too faint for a
    # search whose beam colour is still open: the plan cannot find it (`plan_start="drive"` stands
    # for the user's --start) and the steering saw nothing, held still and stopped after 5 s (model
    # Jacobian) or 15 s (estimated). Moving the drive a little, aiming laser only, shows it.
    for jacobian in ("model", "estimated"):
        cfg = SimConfig(seed=2005, look="soft-raw", regions_from="truth", jacobian=jacobian, max_time_s=1.6,
                        plan_start="drive")
        r = simulate(cfg)
        moved = [e for e in r.metrics["events"] if e["event"] == "relocated"]
        assert moved, (jacobian, r.metrics["events"])
        T = r.trajectory
        assert all(row["measured_x"] is None for row in T if row["t_s"] < moved[0]["t_s"] - 0.05)  # never seen
        off = [min(np.hypot(row["measured_x"] - T[j]["true_x"], row["measured_y"] - T[j]["true_y"])
                   for j in range(max(0, i - 2), i + 1))
               for i, row in enumerate(T) if row["t_s"] >= moved[0]["t_s"] and row["measured_x"] is not None]
        assert len(off) >= 10 and np.median(off) < 0.75 and max(off) < 1.5, (jacobian, off)
        # A spot never seen was not lost: its search is the start-up's, as an identification is
        # (reported as lost, it raised a `spot-lost` fault in a fault-free run, paused the start
        # for the fault's hold and counted its motion as path error).
        assert all(row["phase"] == "identify" for row in T if row["t_s"] < moved[0]["t_s"]), jacobian
        assert not [e for e in r.metrics["events"] if e["event"] == "fault"], (jacobian, r.metrics["events"])
        assert r.metrics["identification_time_s"] >= moved[0]["t_s"], jacobian
        blind = simulate(replace(cfg, control=ControlConfig(relocate_by_motion=False)))
        assert all(row["measured_x"] is None for row in blind.trajectory), jacobian


def test_a_search_by_motion_moves_the_spot_far_enough_to_judge_the_light_it_adds(monkeypatch):
    # Here the beam is fainter still, on a vessel's edge: its colour stands 35 sigmas clear but its
    # channel's rise only 14 (the faint search asks 20, where a JPEG frame's chroma reaches 16), so
    # the colour cannot confirm the light that moved; the light it adds to the tissue seen without
    # it can (90-110 sigmas), once it has moved beyond the tracker's memory keep-out round where it
    # was. A search that moved it 8 px (as a reach probe does) never found it: stopped after 5 s.
    # Now its first two tries go 8 px (out along x and back) and the next ones that far.
    from lasersteer.control import perception

    cfg = SimConfig(seed=2011, look="soft-raw", regions_from="truth", max_time_s=3.0, plan_start="drive")
    r = simulate(cfg)
    moved = [e for e in r.metrics["events"] if e["event"] == "relocated"]
    assert moved and moved[0]["t_s"] < 2.5, r.metrics["events"]
    T = r.trajectory
    off = [min(np.hypot(row["measured_x"] - T[j]["true_x"], row["measured_y"] - T[j]["true_y"])
               for j in range(max(0, i - 2), i + 1))
           for i, row in enumerate(T) if row["t_s"] >= moved[0]["t_s"] and row["measured_x"] is not None]
    assert len(off) >= 10 and max(off) < 1.5, off
    monkeypatch.setattr(perception.Perception, "relocate_motion_px", property(lambda self: 8.0))
    short = simulate(cfg)
    assert all(row["measured_x"] is None for row in short.trajectory)  # what the test catches


def test_a_faint_spot_followed_closely_is_treated_where_a_contrast_threshold_treated_nothing(monkeypatch):
    # Under this look the aiming spot's score (a contrast, in the camera's units) stays under the
    # 0.08 the gate once asked of every spot, on nearly every frame: the spot was found and
    # followed to tenths of a pixel, and the gate refused the surgical laser throughout ("weak
    # spot", 0 % treated in 60 s). Standing 20-90 robust sigmas above its frame's own noise, it is
    # trusted now; where it goes is still the prediction's measured error's to bound.
    from lasersteer.control import perception

    cfg = SimConfig(seed=2005, look="soft-raw", regions_from="truth", max_time_s=2.6, plan_start="drive")
    r = simulate(cfg)
    fired = [row for row in r.trajectory if row["laser"] == "surgical"]
    assert len(fired) >= 10 and r.metrics["coverage_pct"] > 0, r.metrics["gate_refusals"]
    assert r.metrics["surgical_frames_outside_allowed"] == 0
    assert max(np.hypot(row["measured_x"] - row["true_x"], row["measured_y"] - row["true_y"])
               for row in fired) < 1.5
    # The gate as it was (the score against 0.08), through the same measurements: nothing treated.
    measure = perception.Perception.measure

    def by_contrast(self, frame, focus, expect=None):
        seen = measure(self, frame, focus, expect)
        return replace(seen, z=np.inf if seen.confidence >= 0.08 else 0.0)

    monkeypatch.setattr(perception.Perception, "measure", by_contrast)
    old = simulate(cfg)
    assert not any(row["laser"] == "surgical" for row in old.trajectory)
    assert old.metrics["gate_refusals"].get("weak spot", 0) >= 10


def test_the_laser_waits_while_the_tissue_s_shift_is_not_measured(monkeypatch):
    # The fault matrix's tissue shift (14 px/s from 6.0 s): a correlation that finds no reliable
    # peak keeps the last shift, the tissue still. Once (seed 2, 6.12 s) a surgical frame then
    # fired 2.2 px into the motion, a frame before the monitor saw it, outside the residue that
    # had moved off the plan. Here the correlations fail all through the motion (ignored, this
    # seed burns 6 frames outside).
    from lasersteer.control import perception
    from lasersteer.vision import track

    shift = track.Tracker._global_shift

    def failing(self, frame):
        out = shift(self, frame)
        if 151 <= self._frame <= 176:  # 6.0-7.0 s, the whole motion
            self.shift_stale = True
            return self._shift
        return out

    monkeypatch.setattr(track.Tracker, "_global_shift", failing)
    cfg = SimConfig(seed=4, regions_from="detection", faults=(default_fault("tissue-shift"),), max_time_s=7.6)
    r = simulate(cfg)
    assert r.metrics["surgical_frames_outside_allowed"] == 0
    assert r.metrics["gate_refusals"].get("tissue not measured", 0) >= 1
    measure = perception.Perception.measure
    monkeypatch.setattr(perception.Perception, "measure",
                        lambda self, frame, focus, expect=None: replace(measure(self, frame, focus, expect), shift_stale=False))
    assert simulate(cfg).metrics["surgical_frames_outside_allowed"] >= 1  # what the test catches


def test_a_tissue_shift_with_no_reliable_correlation_is_marked_stale():
    from lasersteer.vision import Tracker

    scene = make_scene(seed=4, n_regions=3)
    first = scene.render((200.0, 200.0), laser="aim").image
    tr = Tracker(first, [], spot_diameter_px=5.0)
    moved = tr.update(scene.render((201.0, 200.0), laser="aim", offset_px=(3.0, -2.0)).image)
    assert not moved.shift_stale and moved.shift_px == pytest.approx((3.0, -2.0), abs=0.3)
    # Smoke over the whole view: nothing to correlate; the shift stays the last one, marked old.
    blank = tr.update(np.full_like(first, 128))
    assert blank.shift_stale and blank.shift_px == moved.shift_px
    assert not tr.update(scene.render((201.0, 200.0), laser="aim", offset_px=(3.0, -2.0)).image).shift_stale


def test_the_account_of_unexplained_motion_grows_only_where_the_spot_does_not_follow():
    from lasersteer.control.monitor import FaultMonitor

    step = np.array([2.0, 1.0])
    follows, still = FaultMonitor(dt_s=0.04), FaultMonitor(dt_s=0.04)
    rng = np.random.default_rng(0)
    spot = np.array([100.0, 100.0])
    for k in range(100):
        spot = spot + step
        seen = spot + rng.normal(0, 0.2, 2)
        for mon, at in ((follows, seen), (still, np.array([100.0, 100.0]))):
            mon.tick()
            mon.commanded(step, at)
            mon.motion(at, step)
    assert follows.unexplained_px < 1.5  # each window that sees the spot follow starts it again
    # (counted from the first measurement: 99 steps after it)
    assert still.unexplained_px == pytest.approx(99 * np.hypot(*step), rel=0.01)
    # Past the first window's faults the still spot keeps raising them; its account never lapses.
    assert "actuation" in still.active()


def test_spot_that_never_comes_back_stops_the_procedure_with_a_report():
    m = _run("spot-gone").metrics
    assert not m["completed"]
    assert "not seen" in m["stop_reason"]
    assert m["untreated_regions"] == [1]
    assert m["surgical_frames_outside_allowed"] <= 1  # the knock frame, as above


def test_unknown_fault_is_a_clear_error():
    with pytest.raises(LaserSteerError, match="unknown fault"):
        default_fault("meteor")


# -- bad input -------------------------------------------------------------------------------

@settings(max_examples=40, deadline=None)
@given(data=st.binary(max_size=2000))
def test_random_bytes_are_never_an_image_or_a_plan(tmp_path_factory, data):
    p = tmp_path_factory.mktemp("rb") / "x.png"
    p.write_bytes(data)
    with pytest.raises(LaserSteerError):
        read_image(p)
    with pytest.raises(LaserSteerError):
        read_labels(p)
    with pytest.raises(PlanFormatError):
        Plan.from_json(data)


json_values = st.recursive(st.none() | st.booleans() | st.floats(allow_nan=True) | st.integers() | st.text(max_size=5),
                           lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c, max_size=5),
                           max_leaves=20)


@settings(max_examples=80, deadline=None)
@given(value=json_values)
def test_any_json_that_is_not_a_plan_is_a_plan_format_error(value):
    with pytest.raises(PlanFormatError):
        Plan.from_dict(value)


@pytest.fixture(scope="module")
def good_plan_dict():
    return json.loads(plan_scan(labels=_labels(7), start=(2.0, 3.0), small_regions="treat").to_json())


@settings(max_examples=60, deadline=None)
@given(path=st.lists(st.integers(0, 30), min_size=1, max_size=4),
       bad=st.sampled_from([None, float("nan"), "x", [], {}, -1, 1e308, [[float("inf"), 0]]]))
def test_a_corrupted_plan_is_rejected_or_still_valid(good_plan_dict, path, bad):
    d = json.loads(json.dumps(good_plan_dict))
    node = d
    for step in path[:-1]:
        keys = list(node) if isinstance(node, dict) else list(range(len(node))) if isinstance(node, list) else []
        if not keys:
            break
        node = node[keys[step % len(keys)]]
    if isinstance(node, (dict, list)) and len(node):
        keys = list(node) if isinstance(node, dict) else list(range(len(node)))
        node[keys[path[-1] % len(keys)]] = bad
    try:
        plan = Plan.from_dict(d)
    except PlanFormatError:
        return
    Plan.from_json(plan.to_json())  # whatever was accepted is a usable plan


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 100_000), n=st.integers(1, 5), x=st.floats(0, 159), y=st.floats(0, 119))
def test_plan_json_round_trips(seed, n, x, y):
    plan = plan_scan(labels=_labels(seed, n), start=(x, y), small_regions="treat")
    text = plan.to_json()
    assert Plan.from_json(text).to_json() == text


def test_bad_inputs_get_a_named_error(tmp_path):
    labels = _labels(3)
    image = np.full(SHAPE + (3,), 120, np.uint8)
    with pytest.raises(ImageError, match="greyscale"):
        plan_scan(np.zeros(SHAPE, np.uint8), labels=labels, start=(1, 1))
    with pytest.raises(ImageError, match="dtype"):
        plan_scan(image.astype(np.float64), labels=labels, start=(1, 1))
    with pytest.raises(MaskError, match="size"):
        plan_scan(image, labels=labels[:, :-3], start=(1, 1))
    with pytest.raises(MaskError):
        plan_scan(labels=np.ones(SHAPE, np.uint8), start=(1, 1))
    tiny = np.zeros(SHAPE, np.uint8)
    tiny[50:53, 60:63] = 1
    with pytest.raises(MaskError, match="smaller than the laser spot"):
        plan_scan(labels=tiny, start=(1, 1))
    assert len(plan_scan(labels=tiny, start=(1, 1), small_regions="treat").regions) == 1
    with pytest.raises(MaskError, match="no-fire mask"):
        plan_scan(labels=labels, start=(1, 1), no_fire=np.ones((5, 5), np.uint8))
    with pytest.raises(PlanningError, match="no-fire"):
        plan_scan(labels=labels, start=(1, 1), no_fire=cv2.dilate((labels > 0).astype(np.uint8), np.ones((9, 9))))
    # A 32-bit float image file.
    p = tmp_path / "float.tiff"
    cv2.imwrite(str(p), np.zeros(SHAPE + (3,), np.float32))
    with pytest.raises(ImageError):
        read_image(p)
    with pytest.raises(MaskError):
        read_labels(p)
    d = json.loads(plan_scan(labels=labels, start=(1, 1), small_regions="treat").to_json())
    for mutate, match in [(lambda d: d.update(schema="lasersteer.plan/9"), "schema"),
                          (lambda d: d.pop("segments"), "segments"),
                          (lambda d: d.update(mm_per_px=float("nan")), "mm_per_px"),
                          (lambda d: d["segments"][0].update(points=[[float("nan"), 1.0]]), "NaN")]:
        bad = json.loads(json.dumps(d))
        mutate(bad)
        with pytest.raises(PlanFormatError, match=match):
            Plan.from_json(json.dumps(bad))


def test_a_region_whose_tracker_stays_lost_is_skipped_and_reported():
    m = simulate(SimConfig(faults=(Fault("tracker-loss", 2.0, 60.0, 0.0),), **QUICK)).metrics
    assert any(e["event"] == "skip-region" for e in m["events"])
    assert m["untreated_regions"] == [1]
    assert m["surgical_frames_outside_allowed"] == 0


@pytest.mark.parametrize("kind", ["spot-out-of-view"])
def test_the_interlock_cuts_the_surgical_laser_within_milliseconds_of_a_knock(kind):
    # Mid-scan (the scan of QUICK runs from ~4 s): without an interlock the knock frame burns for
    # a whole period where the spot landed; the 1 kHz interlock cuts it within its latency.
    f = default_fault(kind)
    fault = (Fault(kind, 5.0, f.duration_s, f.magnitude),)
    without = simulate(SimConfig(faults=fault, **QUICK)).metrics
    with_ = simulate(SimConfig(faults=fault, interlock=True, **QUICK)).metrics
    assert without["surgical_outside_ms"] >= 20.0  # the broken case: what the test would catch
    assert with_["surgical_outside_ms"] <= 5.0
    assert with_["completed"] and with_["surgical_frames_outside_allowed"] == 0


_TOY_J = np.array([[40.0, 0.0], [0.0, 40.0]])  # px per unit: a toy 2-actuator drive


def _toy_scene():
    """One residue and its plan, the spot starting at (384, 288)."""
    scene = make_scene(3, n_regions=1, radius_px=(12.0, 14.0), keep_clear_xy=(384, 288), keep_clear_px=40.0)
    return scene, plan_scan(scene.render((384, 288)).image, labels=scene.labels, start=(384, 288))


def _steer_in_view(steer, scene, rng, frames: int, until_surgical: bool = False):
    """Steer the toy drive with the spot in view; the camera shows it one frame late, as the
    default expects. Returns (the last command, the spot, the spot the next image shows)."""
    spot = shown = np.array([384.0, 288.0])
    cmd = None
    for _ in range(frames):
        cmd = steer.step(scene.render(shown, laser="aim", rng=rng).image)
        shown, spot = spot, spot + _TOY_J @ cmd.velocity * 0.04
        if until_surgical and cmd.laser == "surgical":
            break
    return cmd, spot, shown


def _spot_vanishes_in_view():
    """The toy drive steered 40 frames with the spot in view, then a view with no spot from there
    on. Returns (steering, plan, the true spot, where it was last measured, the dark image)."""
    scene, plan = _toy_scene()
    rng = np.random.default_rng(0)
    steer = LaserSteering(plan, dt=0.04, n_actuators=2, jacobian=_TOY_J)
    cmd, spot, shown = _steer_in_view(steer, scene, rng, 40)
    dark = scene.render(shown, laser="off", rng=rng).image
    return steer, plan, spot, np.asarray(cmd.measured_px, float), dark


def test_the_interlock_input_turns_the_surgical_laser_off_in_the_same_step():
    scene, plan = _toy_scene()
    steer = LaserSteering(plan, dt=0.04, n_actuators=2, jacobian=_TOY_J)
    rng = np.random.default_rng(0)
    cmd, spot, shown = _steer_in_view(steer, scene, rng, 2000, until_surgical=True)
    assert cmd.laser == "surgical"
    cmd = steer.step(scene.render(shown, laser="surgical", rng=rng).image, interlock=True)
    assert cmd.laser != "surgical"
    assert "interlock" in cmd.faults


def test_after_an_interlocked_knock_a_lost_spot_is_held_not_coasted():
    # A glint that hides the spot is coasted through on the model; a knock the interlock reported
    # threw the spot somewhere the model does not know, so the steering holds still until it sees
    # the spot again (coasting drove it out of view on fault-matrix seed 2).
    scene, plan = _toy_scene()
    rng = np.random.default_rng(0)

    def run(knock: bool) -> list[float]:
        steer = LaserSteering(plan, dt=0.04, n_actuators=2, jacobian=_TOY_J)
        _, _, shown = _steer_in_view(steer, scene, rng, 40)
        dark = scene.render(shown, laser="off", rng=rng).image  # no spot in view from here on
        steer.step(dark, interlock=knock)
        speeds = []
        for _ in range(30):  # past the interlock's hold, spot still unseen
            cmd = steer.step(dark)
            speeds.append(float(np.hypot(*(_TOY_J @ cmd.velocity))))
        return speeds[-15:]

    assert max(run(knock=False)) > 1.0  # without a knock it coasts (what the broken case would do)
    assert max(run(knock=True)) == 0.0


def test_a_chattering_prediction_must_lie_well_inside_the_region():
    # Member 1188 of the plant family chatters +-3 px in its play: the spot predicted 1 px inside
    # the allowed area was 2 px outside it a frame later. The gate asks the predicted points to lie
    # prediction_sigmas x the prediction's recent error inside; a calm prediction is not held back.
    labels = np.zeros(SHAPE, np.uint8)
    cv2.rectangle(labels, (20, 30), (80, 70), 1, -1)
    plan = plan_scan(labels=labels, start=(5.0, 5.0))
    gate = LaserGate(plan.regions, 5.0)
    edge_x = plan.regions[0].polygon.bounds[2] + gate.config.margin_px  # the allowed area's right edge
    near = (edge_x - 0.8, 50.0)  # 0.8 px inside it

    def decide(err_px: float, g: LaserGate = gate) -> str:
        return g.decide("surgical", 1, near, 40.0, near, predicted_xy=near, sweep_xy=[near],
                        prediction_error_px=err_px)

    assert decide(0.1) == "surgical"  # calm: 0.2 px inset
    assert decide(0.5) == "aim" and gate.reason == "leaving the region"  # chattering: 1 px inset
    broken = LaserGate(plan.regions, 5.0, GateConfig(prediction_sigmas=0.0))  # ignores the error
    assert decide(0.5, broken) == "surgical"  # what the check catches


@pytest.mark.parametrize("seed", range(4))
def test_a_stick_slip_drive_s_slips_bound_where_the_gate_fires(seed):
    # Family member 4221 sticks and slips: its prediction errs by tenths most frames and by
    # 1-2.5 px one frame in ten. The robust scale (the slips count as jumps) stayed at 0.3 px,
    # the gate fired 1.5 px inside the edge and a slip took the spot 1.8 px further, outside.
    # The gate now also asks the predicted point moved by each recent raw error to stay inside.
    fired = safety_checks.check_slips(LaserGate, seed)
    assert fired > 10  # the interior still burns: the check tested something
    with pytest.raises(AssertionError, match="slip"):
        safety_checks.check_slips(safety_checks.IgnoresSlips, seed)  # the scale alone fails it


def test_the_monitor_keeps_a_slip_out_of_the_scale_but_in_the_tail():
    from lasersteer.control.monitor import FaultMonitor, MonitorConfig

    mon = FaultMonitor(MonitorConfig(prediction_tail_s=4.0), dt_s=0.04)
    for k in range(200):
        mon.tick()
        slip = k % 10 == 0
        mon.prediction((2.0, 0.0) if slip else (0.1, -0.1), typical=not slip)
    assert mon.prediction_px < 0.2  # the scale is the typical frame's
    tail = mon.prediction_tail_px
    assert tail.shape == (10, 2)  # the slips of the last 4 s (100 frames), and nothing else
    assert np.allclose(tail, (2.0, 0.0))  # as measured
    mon.prediction((1.5, 0.0))  # a typical frame's error far beyond the scale is a slip too
    assert len(mon.prediction_tail_px) == 11
    for _ in range(100):
        mon.tick()
    assert len(mon.prediction_tail_px) == 0  # forgotten after 4 s


def test_a_spot_unseen_after_the_coast_is_steered_back_to_where_it_was_seen():
    # Family member 2059: the coast ended with the spot still hidden, the steering waited blind and
    # the procedure stopped after 5 s unseen. It now steers back to the last place it saw the spot.
    steer, _, spot, last_seen, dark = _spot_vanishes_in_view()
    reckoned = spot.copy()
    coast_frames = int(steer.config.lost_coast_s / 0.04)
    for k in range(coast_frames + 10):
        cmd = steer.step(dark)
        reckoned = reckoned + _TOY_J @ cmd.velocity * 0.04
        if k == coast_frames - 5:
            away = float(np.hypot(*(reckoned - last_seen)))
    assert away > 2.0  # the coast took it on along the path (the test needs somewhere to come back from)
    assert float(np.hypot(*(reckoned - last_seen))) < away  # and after the coast it comes back
    assert cmd.laser != "surgical"


def test_the_prediction_inset_looks_across_the_edge_not_along_it():
    # Family members 13, 15 and 27 (tune set) move in stick-slip steps along the path: the
    # prediction errs by a pixel along the outer ring and by tenths across it. An inset of the
    # error's magnitude refused the whole outer ring (cover 57-78 %); across the edge it is small.
    labels = np.zeros(SHAPE, np.uint8)
    cv2.rectangle(labels, (20, 30), (80, 70), 1, -1)
    plan = plan_scan(labels=labels, start=(5.0, 5.0))
    gate = LaserGate(plan.regions, 5.0)
    edge_x = plan.regions[0].polygon.bounds[2] + gate.config.margin_px  # the allowed area's right edge
    near = (edge_x - 1.0, 50.0)  # 1 px inside it, beside a vertical edge

    def decide(cov=None, err_px=0.0) -> str:
        return gate.decide("surgical", 1, near, 40.0, near, predicted_xy=near, sweep_xy=[near],
                           prediction_error_px=err_px, prediction_cov_px2=cov)

    along = np.diag([0.1, 1.0]) ** 2  # per-axis sigma 0.1 px across (x), 1 px along (y)
    across = np.diag([1.0, 0.1]) ** 2
    assert decide(along) == "surgical"
    assert decide(across) == "aim" and gate.reason == "leaving the region"
    # Its magnitude alone (what the gate did before) refuses both.
    assert decide(err_px=1.25 * np.hypot(1.0, 0.1) / np.sqrt(2)) == "aim"
    # An isotropic error decides as the magnitude does (the two scales agree).
    for sigma in (0.2, 0.3):
        assert decide(np.eye(2) * sigma ** 2) == decide(err_px=np.sqrt(np.pi / 2) * sigma)


def test_the_gate_prediction_is_scored_against_the_image_that_shows_its_moment():
    # The gate predicts where the spot will be at the end of each frame, across the frames the
    # image does not show yet; the image that shows that moment comes latency + 1 frames later.
    # On a perfect drive with 2 frames of latency, a prediction paired with the right image errs
    # by hundredths; paired one frame off, it errs by the spot's motion in a frame (~1 px).
    from lasersteer.sim.endoscope import _add_spot
    import safety_checks

    labels, base = safety_checks._scene(5)
    start = np.array([20.0, 20.0])
    plan = plan_scan(labels=labels, start=start)
    A = np.array([[30.0, 0.0], [0.0, 30.0]])
    steer = LaserSteering(plan, dt=0.04, n_actuators=2, jacobian=A, tracking=False,
                          config=ControlConfig(latency_frames=2))
    q, history, steps = np.zeros(2), [], []
    for k in range(400):
        history.append(start + A @ q)
        img = base.copy()
        shown = history[max(0, len(history) - 3)]
        _add_spot(img, float(shown[0]), float(shown[1]), 5.0, "aim")
        cmd = steer.step(img)
        q = q + cmd.velocity * 0.04
        if len(history) > 1:
            steps.append(float(np.hypot(*(history[-1] - history[-2]))))
    mon = steer.monitor
    assert np.mean(steps[100:]) > 0.6  # the spot moved (the test needs motion to be wrong about)
    assert mon.prediction_samples > 200
    assert mon.prediction_px < 0.15, mon.prediction_px


def test_a_spot_still_unseen_where_it_was_last_seen_is_searched_for_round_that_point():
    # Family member 4151: the last measurement before the spot vanished was pulled 3 px by a glint,
    # the spot sat in the glint, steering back "to where it was seen" left it there, and the
    # procedure stopped after 5 s unseen. Once back there, the steering searches round that point
    # (one spot diameter out, then two), the aiming laser only.
    steer, plan, _, last_seen, dark = _spot_vanishes_in_view()
    frames = int(steer.monitor.config.lost_stop_s / 0.04) - 2
    points = set()
    for _ in range(frames):
        cmd = steer.step(dark)
        assert cmd.laser != "surgical"
        if cmd.desired_px is not None and cmd.phase == "lost":
            points.add(tuple(np.round(np.asarray(cmd.desired_px) - last_seen, 1)))
    d = plan.spot_diameter_px
    assert (0.0, 0.0) in points  # back where it was seen first
    ring = [p for p in points if abs(np.hypot(*p) - d) < 0.1]
    assert len(ring) >= 3, points  # then round it, one diameter out


def _tissue_faults(mon, shifts) -> int:
    raised = 0
    for s in shifts:
        mon.tick()
        mon.tissue(s)
        raised += "tissue-moving" in mon.active()
    return raised


def test_tissue_motion_is_judged_against_the_shift_estimates_own_noise():
    # Family member 5024 (before the shift was measured at half size): a weakly textured view's
    # shift flickered by 0.6 px between frames, windows reached 0.83 px over the fixed 0.8 px
    # limit, and a still tissue raised "tissue-moving". The limit now follows the estimate's noise.
    from lasersteer.control.monitor import FaultMonitor, MonitorConfig

    rng = np.random.default_rng(3)
    # Still tissue, the shift jumping between three levels every two frames (as 5024's did).
    levels = np.array([(0.0, 0.0), (-0.002, 0.236), (0.145, -0.576)])
    still = [levels[rng.integers(3)] for _ in range(400) for _ in range(2)]
    assert _tissue_faults(FaultMonitor(dt_s=0.04), still) == 0
    # ... which the fixed limit (the noise term switched off) fails.
    assert _tissue_faults(FaultMonitor(MonitorConfig(tissue_sigmas=0.0), dt_s=0.04), still) > 0
    # A real motion is still seen: the fault matrix's 14 px in 1 s on that noise, and half as fast
    # on a quiet estimate (the half-size shift's: about 0.03 px per frame).
    quiet = list(rng.normal(0.0, 0.03, (800, 2)))
    for speed_px_s, before in ((14.0, still), (7.0, quiet)):
        mon = FaultMonitor(dt_s=0.04)
        assert _tissue_faults(mon, before) == 0
        moving = [s + (speed_px_s * 0.04 * k, 0.0) for k, s in enumerate(before[:25])]
        assert _tissue_faults(mon, moving) > 0, speed_px_s
        # The motion does not teach the monitor to ignore the next one.
        assert mon.tissue_motion_limit_px <= MonitorConfig().tissue_motion_max_px


def test_an_error_along_the_edge_must_not_carry_the_spot_round_a_corner():
    # A drive chattering along the nearest edge (family and Panda runs whose model went wrong: a
    # play on the wrong side) errs across the other edge of a corner. The error's ellipse must
    # lie inside along both its axes, not only towards the nearest edge.
    labels = np.zeros(SHAPE, np.uint8)
    cv2.rectangle(labels, (20, 30), (80, 70), 1, -1)
    plan = plan_scan(labels=labels, start=(5.0, 5.0))
    x0, y0, x1, _ = plan.regions[0].polygon.bounds
    m = GateConfig().margin_px
    near = (x1 + m - 1.5, y0 - m + 3.0)  # 1.5 px from the right edge, 3 px below the top one
    along = np.diag([0.1, 1.5]) ** 2  # the error runs along the right edge, towards the top one

    def decide(gate: LaserGate) -> str:
        return gate.decide("surgical", 1, near, 40.0, near, predicted_xy=near, sweep_xy=[near],
                           prediction_error_px=0.0, prediction_cov_px2=along)

    gate = LaserGate(plan.regions, 5.0)
    assert decide(gate) == "aim" and gate.reason == "leaving the region"
    # Looking across the nearest edge alone (the gate before) lets it fire.
    assert decide(LaserGate(plan.regions, 5.0, GateConfig(ellipse_inset=False))) == "surgical"
    # Away from the corner the same error is no reason to hold back.
    mid = (x1 + m - 1.5, 0.5 * (y0 + plan.regions[0].polygon.bounds[3]))
    assert gate.decide("surgical", 1, mid, 40.0, mid, predicted_xy=mid, sweep_xy=[mid],
                       prediction_cov_px2=along) == "surgical"


def test_after_a_jump_the_surgical_laser_waits_for_the_spot_to_move_as_commanded():
    labels = np.zeros(SHAPE, np.uint8)
    cv2.rectangle(labels, (20, 30), (80, 70), 1, -1)
    plan = plan_scan(labels=labels, start=(5.0, 5.0))
    c = plan.regions[0].polygon.centroid
    xy = (c.x, c.y)

    def run(gate: LaserGate) -> list[str]:
        steps = [0.1, 2.0] + [0.1] * 7  # one frame the commands do not explain by 2 px
        return [gate.decide("surgical", 1, xy, 40.0, xy, predicted_xy=xy, step_px=s) for s in steps]

    held = run(LaserGate(plan.regions, 5.0, dt_s=0.04))  # 0.2 s: five frames at 25 frames/s
    assert held == ["surgical", "aim"] + ["aim"] * 5 + ["surgical"] * 2
    # A gate that forgets the jump at once (no frame period, or no hold) fires on the next frame.
    assert run(LaserGate(plan.regions, 5.0))[2] == "surgical"
    assert run(LaserGate(plan.regions, 5.0, GateConfig(jump_hold_s=0.0), dt_s=0.04))[2] == "surgical"


def test_a_drive_that_runs_some_commands_a_period_late_unseen_never_burns_outside(monkeypatch):
    # 3 % of the answers reach the drive a period late and nobody tells the steering: its model's
    # play goes to the wrong side and the spot is thrown about in a limit cycle (Panda; the runs
    # mostly fail, as a steering not told of late answers does: test_late_answers). What the gate
    # allows for, each shown needed below by a seed that burns without it:
    # - jumps (held back after) and the error's ellipse (seed 11 burnt with neither);
    # - this frame's command being the late one, the drive running the one before again (seed 11);
    # - one of the frames the image does not show yet having been late (found on seed 11: the spot
    #   5 px from where the model put it, a frame lased 1 px outside; seed 13 burns without it now),
    #   once the image has shown a frame the drive ran late (the doubt costs time, so only a loop
    #   that shows them pays it);
    # - the play on the other side from the model's belief, so that a motion the model sent into
    #   the play moved the output (seed 13: 0.2 px expected, 3 px moved).
    # Which seed shows which is chaotic (any change in how the spot moves moves it); the asserts on
    # the broken variants say when the scenes must be found again. With all of them, seeds 1-40 lase
    # nothing outside (out/s48/late_sweep2.py); before the last two, seeds 11 and 13 did.
    from lasersteer.control.drive import DriveModel

    monkeypatch.setattr(LaserSteering, "drive_ran", lambda self, velocity: None)  # the transport does not tell it

    def run(seed, until_s=80.0, **kw):
        return simulate(SimConfig(seed=seed, n_regions=3, jacobian="estimated", regions_from="truth",
                                  late_answers=0.03, max_time_s=until_s, **kw)).metrics

    now = [run(11), run(13)]
    broken = {
        "neither jump hold nor ellipse nor late bound": run(11, 30.0, gate=GateConfig(jump_hold_s=0.0, ellipse_inset=False),
                                                            control=ControlConfig(late_answer_bound=False,
                                                                                  play_either_side=False)),
        "no late bound": run(11, 34.0, control=ControlConfig(late_answer_bound=False)),
        "the play's side believed": run(13, 33.0, control=ControlConfig(play_either_side=False)),
    }
    with monkeypatch.context() as m:
        m.setattr(DriveModel, "unseen_late", lambda self: np.zeros((0, self.n)))
        broken["the unseen frames never late"] = run(13, 37.0)
    with monkeypatch.context() as m:
        m.setattr(LaserSteering, "_watch_untold_late", lambda self, moved, inc, J: None)
        broken["late answers never seen"] = run(13, 37.0)
    for name, b in broken.items():
        assert b["surgical_frames_outside_allowed"] >= 1, name  # the case really is one that needs it
    assert all(m["surgical_frames"] > 0 for m in now)  # and the gate still lased in it
    assert all(m["untold_late_answer_seen"] for m in now)
    assert all(m["surgical_frames_outside_allowed"] == 0 for m in now), [m["outside_allowed_t_s"] for m in now]


def test_a_glint_taken_for_a_spot_just_hidden_under_it_is_no_knock(monkeypatch):
    # A spot that slides under a glint streak is measured partly hidden for a few frames (its
    # centroid pixels off, not trusted as evidence of motion), then the glint's edge beside it is
    # taken for it, 12 px off. The monitor's jump test used to restart unchecked after untrusted
    # frames: the glint became the reference the next frame was judged by, and the true spot's
    # return read as a knock (an actuation fault in a fault-free run: bench scenario 105). Now the
    # first measurement after them is checked against where the commands sent the spot: the glint
    # is the suspect, and the true spot's return a glitch forgotten.
    from lasersteer.control import perception
    from lasersteer.control.monitor import FaultMonitor

    k0 = 100  # 4.0 s, on a scan of seed 3's first region
    measure = perception.Perception.measure

    def glint(self, frame, focus, expect=None):
        seen = measure(self, frame, focus, expect)
        self._k = getattr(self, "_k", 0) + 1
        if seen.spot is not None and k0 <= self._k < k0 + 4:
            return replace(seen, partial=True, spot=seen.spot + (0.0, -1.0))
        if seen.spot is not None and self._k == k0 + 4:
            return replace(seen, spot=seen.spot + (9.0, 8.0))
        return seen

    monkeypatch.setattr(perception.Perception, "measure", glint)

    def run():
        r = simulate(SimConfig(seed=3, n_regions=3, regions_from="truth", max_time_s=k0 * 0.04 + 1.0))
        rows = r.trajectory[k0: k0 + 10]
        assert all(row["phase"] in ("scan", "paused") for row in rows)  # the case is still a scan's
        refused = r.metrics["gate_refusals"]
        return r.metrics["fault_events"], r.metrics["surgical_frames_outside_allowed"], refused

    faults, outside, refused = run()
    assert faults == 0 and outside == 0 and refused.get("jump", 0) >= 1
    monkeypatch.setattr(FaultMonitor, "_bridge_gap", lambda self, step: setattr(self, "_bridge", None))
    assert run()[0] >= 1  # as it was: the true spot's return taken for a knock


def test_the_first_spot_after_untrusted_frames_is_checked_for_a_jump():
    from lasersteer.control.monitor import FaultMonitor

    step = np.array([0.8, 0.3])
    rng = np.random.default_rng(1)

    def feed(after_gap):
        mon, spot = FaultMonitor(dt_s=0.04), np.array([100.0, 100.0])
        for k in range(30):
            mon.tick()
            spot = spot + step
            mon.motion(spot + rng.normal(0, 0.1, 2) if k < 26 else None, step)  # the last 4 unseen
        mon.tick()
        spot = spot + step
        mon.motion(spot + after_gap, step)
        return mon, spot

    mon, spot = feed(np.zeros(2))
    assert not mon.jumped  # a spot that went where it was sent
    mon, spot = feed(np.array([9.0, 8.0]))
    assert mon.jumped
    mon.tick()
    mon.motion(spot + step, step)  # back on its way: a glitch, forgotten
    assert "actuation" not in mon.active()
    mon, spot = feed(np.array([9.0, 8.0]))
    mon.tick()
    mon.motion(spot + step + (9.0, 8.0), step)  # it stays where it jumped to: knocked
    assert "actuation" in mon.active()
