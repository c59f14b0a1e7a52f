import csv
import dataclasses

import cv2
import numpy as np
import pytest

from lasersteer import ControlConfig, LaserSteering
from lasersteer.control.gate import GateConfig, LaserGate
from lasersteer.pipeline import plan_scan
from lasersteer.sim.endoscope import make_scene
from lasersteer.io import TRAJECTORY_COLUMNS, write_run
from lasersteer.sim.loop import SimConfig, simulate
from lasersteer.geometry import distance_to_path
from lasersteer.sim.plant import PlantConfig

SMALL = dict(n_regions=2, region_radius_px=(10.0, 14.0), max_time_s=120.0)


@pytest.fixture(scope="module")
def follow_run():
    return simulate(SimConfig(seed=3, controller="follow", regions_from="truth", **SMALL))


def test_follow_controller_tracks_and_covers(follow_run):
    m = follow_run.metrics
    assert m["completed"]
    assert m["mean_error_um"] < 40.0
    assert m["coverage_pct"] > 97.0
    # Planned on the truth, the planned regions are the residues: both covers agree.
    assert abs(m["coverage_planned_pct"] - m["coverage_pct"]) < 0.5
    assert m["collateral_pct"] < 5.0
    assert m["surgical_frames_off_region"] == 0


def test_surgical_laser_never_on_a_transit(follow_run):
    rows = follow_run.trajectory
    assert any(r["laser"] == "surgical" for r in rows)
    for r in rows:
        if r["phase"] in ("transit", "identify", "lost", "done"):
            assert r["laser"] != "surgical", r


def test_paper_controller_completes_with_its_threshold():
    m = simulate(SimConfig(seed=3, controller="paper", regions_from="truth", **SMALL)).metrics
    assert m["completed"]
    assert m["pattern"] == "sinusoid"
    # errors at arrival are those the 1 px threshold lets through (paper §IV: ~86 um)
    assert 40.0 < m["desired_error_um"] < 120.0
    assert m["coverage_pct"] > 95.0


def test_model_free_estimation_on_a_rotated_mirrored_camera():
    plant = PlantConfig(camera_yaw_rad=2.2, camera_mirror=True)
    r = simulate(SimConfig(seed=5, controller="follow", jacobian="estimated", regions_from="truth", plant=plant,
                           **SMALL))
    m = r.metrics
    assert m["identification_time_s"] > 0
    assert m["completed"]
    assert m["mean_error_um"] < 60.0
    assert m["coverage_pct"] > 95.0


def test_outputs_exist_and_trajectory_has_its_columns(follow_run, tmp_path):
    paths = write_run(follow_run, tmp_path)
    with open(paths["trajectory"]) as fh:
        reader = csv.DictReader(fh)
        assert tuple(reader.fieldnames) == TRAJECTORY_COLUMNS
        rows = list(reader)
    assert len(rows) == len(follow_run.trajectory)
    assert {r["laser"] for r in rows} <= {"off", "aim", "surgical"}
    for name in ("overlay", "error", "labels"):
        img = cv2.imread(str(paths[name]), cv2.IMREAD_UNCHANGED)
        assert img is not None and img.size > 0 and img.std() > 0
    assert paths["metrics"].stat().st_size > 0 and paths["plan"].stat().st_size > 0


def test_video_is_written(tmp_path):
    r = simulate(SimConfig(seed=4, n_regions=1, region_radius_px=(8.0, 9.0), regions_from="truth",
                           max_time_s=20.0), keep_frames=True)
    paths = write_run(r, tmp_path, video=True)
    assert paths["video"].stat().st_size > 1000


def test_laser_steering_api_drives_a_user_plant_without_a_model():
    """A user's own 2-actuator robot, mapping unknown to lasersteer: s = s0 + A q."""
    scene = make_scene(8, n_regions=1, radius_px=(10.0, 12.0))
    rng = np.random.default_rng(0)
    theta = 0.9
    A = 300.0 * np.array([[np.cos(theta), np.sin(theta)], [np.sin(theta), -np.cos(theta)]])  # mirrored
    s0 = np.array([300.0, 300.0])
    q = np.zeros(2)
    frame = scene.render(s0, rng=rng)
    plan = plan_scan(frame.image, labels=scene.labels, start=s0)
    # This loop shows each command's effect in the next frame: no extra camera latency.
    steer = LaserSteering(plan, dt=0.04, n_actuators=2, jacobian=None, config=ControlConfig(latency_frames=0))
    laser = "aim"
    for _ in range(3000):
        frame = scene.render(s0 + A @ q, laser=laser, rng=rng)
        cmd = steer.step(frame.image)
        assert cmd.velocity.shape == (2,) and cmd.laser in ("off", "aim", "surgical")
        laser = cmd.laser if cmd.laser != "off" else "aim"
        q = q + cmd.velocity * 0.04
        if cmd.done:
            break
    assert cmd.done
    J = steer.jacobian
    assert np.allclose(J, A, rtol=0.2, atol=30)


def test_gate_blocks_every_unsafe_case():
    mask = np.zeros((60, 60), np.uint8)
    mask[20:40, 20:40] = 1
    plan = plan_scan(labels=mask, start=(5, 5))
    gate = LaserGate(plan.regions, 5.0, GateConfig(margin_px=0.0))
    inside, outside = (30.0, 30.0), (10.0, 10.0)
    assert gate.decide("surgical", 1, inside, 40.0, inside) == "surgical"
    assert gate.decide("aim", 1, inside, 40.0, inside) == "aim"
    assert gate.decide("surgical", 1, outside, 40.0, outside) == "aim"
    assert gate.decide("surgical", 1, None, 40.0, inside) == "aim"
    assert gate.decide("surgical", 1, inside, 0.0, inside) == "aim"
    assert gate.decide("surgical", 1, inside, 40.0, (33.0, 30.0)) == "aim"
    assert gate.decide("surgical", 1, inside, 40.0, inside, fault=True) == "aim"
    assert gate.decide("surgical", 2, inside, 40.0, inside) == "aim"
    assert gate.decide("surgical", 1, inside, 40.0, inside, predicted_xy=outside) == "aim"
    assert gate.decide("surgical", 1, inside, 40.0, inside, done=True) == "off"
    with pytest.raises(Exception):
        LaserGate(plan.regions, 5.0, GateConfig(margin_px=3.0))


def test_curved_surface_with_an_estimated_jacobian():
    plant = PlantConfig(surface_curvature_per_mm=1 / 200)
    m = simulate(SimConfig(seed=6, jacobian="estimated", regions_from="truth", plant=plant, **SMALL)).metrics
    assert m["completed"]
    assert m["mean_error_um"] < 60.0 and m["coverage_pct"] > 95.0


def test_identification_measures_the_wires_backlash_without_being_told():
    m = simulate(SimConfig(seed=2, jacobian="estimated", regions_from="truth", n_regions=1,
                           region_radius_px=(10.0, 12.0), max_time_s=40.0)).metrics
    play = m["identified_backlash"]
    assert play is not None
    assert all(abs(b - 0.004) < 0.0005 for b in play[7:])  # the wires' 0.004 rad
    assert all(b == 0.0 for b in play[:7])  # the arm's joints have none


def _repeated_point_plan():
    from dataclasses import replace

    from lasersteer.planning.plan import Segment

    labels = np.zeros((120, 160), np.uint8)
    cv2.circle(labels, (80, 60), 18, 1, -1)
    plan = plan_scan(labels=labels, start=(10.0, 10.0), spot_diameter_px=5.0, mm_per_px=0.12)
    segs = list(plan.segments)
    i = next(k for k, s in enumerate(segs) if s.kind == "scan" and len(s.points) > 3)
    segs.insert(i + 1, Segment("scan", segs[i].region, segs[i].points[-1:].copy()))
    return replace(plan, segments=tuple(segs)), labels


def test_a_repeated_path_point_does_not_stop_the_reference():
    # A single shot planned exactly where a pass ends gave a zero-length step whose
    # "curvature" was 3e8 /px: the curvature-limited speed fell to ~0 and the reference
    # dwelt there, surgical laser on, for 511 s (seed 202).
    from lasersteer.control.reference import PathReference

    plan, _ = _repeated_point_plan()
    cfg = ControlConfig()
    path = PathReference(plan)
    assert np.isfinite(path.kappa).all() and path.kappa.max() < 10.0
    path.set_profile(cfg.scan_speed_px_s, cfg.transit_speed_px_s, cfg.lateral_accel_px_s2, cfg.accel_px_s2,
                     cfg.min_speed_px_s)
    assert (path.speed[:-1] >= cfg.min_speed_px_s - 1e-9).all()
    # Run the reference itself at full share: it reaches the end no later than the floor allows.
    frames = 0
    while not path.done:
        _, on_shot = path.advance(0.04)
        frames += 1
        assert frames * 0.04 <= path.length / cfg.min_speed_px_s + 1.0
    assert path.sigma == pytest.approx(path.length)


def test_the_follower_completes_a_plan_with_a_repeated_point():
    # The whole follower (not only its speed profile) on the plan above, with a perfect drive.
    plan, labels = _repeated_point_plan()
    scene_img = np.zeros((120, 160, 3), np.uint8)
    scene_img[:] = (90, 90, 180)
    A = np.array([[40.0, 0.0], [0.0, 40.0]])
    q = np.zeros(2)
    s0 = np.array([10.0, 10.0])
    steer = LaserSteering(plan, dt=0.04, n_actuators=2, jacobian=A, tracking=False,
                          config=ControlConfig(latency_frames=0))
    from lasersteer.sim.endoscope import _add_spot

    for k in range(4000):
        img = scene_img.copy()
        _add_spot(img, *(s0 + A @ q), 5.0, "aim")
        cmd = steer.step(img)
        q = q + cmd.velocity * 0.04
        if cmd.done:
            break
    assert cmd.done and steer.report()["completed"]
    assert k * 0.04 < 120.0


def test_reference_is_not_held_for_good_by_a_chattering_prediction():
    # Seed 101 with the estimated Jacobian: the commands chattered inside the wires' play, the
    # predicted spot swung by a pixel around the reference while the spot sat on it, and the
    # reference waited until the 900 s time limit. The watchdog lets a measured spot release it.
    m = simulate(SimConfig(seed=101, n_regions=4, jacobian="estimated", max_time_s=200.0)).metrics
    assert m["completed"], m["stop_reason"]
    assert m["procedure_time_s"] < 120.0
    assert m["surgical_frames_outside_allowed"] == 0


def _hidden_spot_run(hide, controller: str = "follow", paint=None):
    """A perfect 2-actuator drive; the spot is not drawn while ``hide(k, spot_xy, steer)`` says so;
    ``paint(image, steer)`` draws on every frame (a glint)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from safety_checks import _scene
    from lasersteer.sim.endoscope import _add_spot

    labels, base = _scene(5)
    start = np.array([20.0, 20.0])
    plan = plan_scan(labels=labels, start=start)
    A = np.array([[30.0, 0.0], [0.0, 30.0]])
    q = np.zeros(2)
    steer = LaserSteering(plan, dt=0.04, n_actuators=2, jacobian=A, tracking=False, controller=controller,
                          config=ControlConfig(latency_frames=0))
    lased = []
    for k in range(3000):
        true = start + A @ q
        img = base.copy()
        if paint is not None:
            paint(img, steer)
        if not hide(k, true, steer):
            _add_spot(img, float(true[0]), float(true[1]), 5.0, "aim")
        cmd = steer.step(img)
        if cmd.laser == "surgical":
            lased.append(true.copy())
        q = q + cmd.velocity * 0.04
        if cmd.done:
            break
    return steer.report(), lased, labels


def test_a_stretch_coasted_while_the_spot_was_lost_is_revisited():
    state = {"hid": 0}

    def hide(k, xy, steer):
        # Hide the spot for 20 frames once, in the middle of the first scan.
        if steer.path.scan[steer.path.index(steer.path.sigma)] and steer.progress > 0.2 and state["hid"] < 20:
            state["hid"] += 1
            return True
        return False

    report, lased, _ = _hidden_spot_run(hide)
    assert report["completed"]
    assert any(e["event"] == "revisit" for e in report["events"])
    assert report["untreated_stretches"] == []


def test_a_stretch_lost_twice_is_reported_untreated():
    where = {}

    def hide(k, xy, steer):
        # A glint that swallows the spot at one place along the path, every time it passes.
        i = steer.path.index(steer.path.sigma)
        if "s" not in where and steer.path.scan[i] and steer.progress > 0.2:
            where["s"] = steer.path.sigma
        return "s" in where and where["s"] <= steer.path.sigma <= where["s"] + 8.0

    report, _, _ = _hidden_spot_run(hide)
    assert report["untreated_stretches"], report["events"][-5:]
    assert report["untreated_stretches"][0]["region"] is not None


@pytest.mark.parametrize("controller", ["follow", "paper"])
def test_a_glint_on_the_path_is_coasted_through(controller):
    # A glint that hides the spot wherever it lies on it, a third of the way along the first scan:
    # waiting for the spot there would wait for good (the procedure stopped after 5 s).
    glint = {}

    def hide(k, xy, steer):
        if "xy" not in glint:
            scan = np.flatnonzero(steer.path.scan)
            glint["xy"] = steer.path.pts[scan[len(scan) // 6]]
        return bool(np.hypot(*(xy - glint["xy"])) < 3.0)

    report, lased, labels = _hidden_spot_run(hide, controller)
    assert report["completed"], report["stop_reason"]
    assert report["untreated_stretches"], "what the spot could not be seen over is reported"
    for xy in lased:
        assert labels[int(round(xy[1])), int(round(xy[0]))] > 0


def _streak_run(draw_glint: bool, glint_elsewhere: bool = False):
    """A glint streak 20 px along the first scan hides the spot wherever the spot is on it (~0.6 s
    at scan speed). With ``draw_glint`` False the spot vanishes there with no glint in the image
    (a laser that went dark); ``glint_elsewhere`` draws the streak 60 px away from where it hides."""
    streak = {}

    def where(steer):
        if "pts" not in streak:
            scan = np.flatnonzero(steer.path.scan)
            i0 = scan[len(scan) // 6]
            on = (steer.path.s >= steer.path.s[i0]) & (steer.path.s <= steer.path.s[i0] + 20.0)
            streak["pts"] = steer.path.pts[on]
        return streak["pts"]

    def paint(img, steer):
        if draw_glint:
            pts = where(steer) + (60.0 if glint_elsewhere else 0.0)
            cv2.polylines(img, [np.round(pts).astype(np.int32)], False, (255, 255, 255), 1)

    def hide(k, xy, steer):
        return bool(np.min(np.hypot(*(where(steer) - xy).T)) < 2.5)

    return _hidden_spot_run(hide, paint=paint)


def test_a_glint_streak_along_the_path_hides_the_spot_without_a_fault():
    # Family members 2037, 2059, 2134 and 2158 raised spot-lost (and paused) where the spot crossed
    # a glint streak for longer than spot_hidden_s: a glint where the model puts the spot explains
    # an unseen spot; away from any glint the same disappearance is a fault.
    def lost_events(report):
        return [e for e in report["events"] if e["event"] == "fault" and e["detail"] == "spot-lost"]

    report, lased, labels = _streak_run(draw_glint=True)
    assert report["completed"], report["stop_reason"]
    assert any(e["event"] == "revisit" for e in report["events"]), "the streak did hide the spot"
    assert lost_events(report) == []
    for xy in lased:
        assert labels[int(round(xy[1])), int(round(xy[0]))] > 0
    # The same disappearance with no glint where the spot is (none at all, or one far away): lost.
    assert lost_events(_streak_run(draw_glint=False)[0])
    assert lost_events(_streak_run(draw_glint=True, glint_elsewhere=True)[0])


def test_the_reference_leaves_a_single_shot_once_its_dwell_is_over():
    # A sliver region (a no-fire zone cut it off) is one shot between two transits; resting on it,
    # the reference read the shot's zero speed and stayed there until the time limit (seed 2).
    from dataclasses import replace

    from lasersteer.control.reference import PathReference
    from lasersteer.planning.plan import Segment

    plan, _ = _repeated_point_plan()
    a, b, c = np.array([[30.0, 30.0], [40.0, 30.0]]), np.array([[40.0, 30.0]]), np.array([[40.0, 30.0], [50.0, 40.0]])
    segs = (Segment("transit", None, a), Segment("scan", plan.regions[0].id, b), Segment("transit", None, c))
    path = PathReference(replace(plan, segments=segs))
    cfg = ControlConfig()
    path.set_profile(cfg.scan_speed_px_s, cfg.transit_speed_px_s, cfg.lateral_accel_px_s2, cfg.accel_px_s2,
                     cfg.min_speed_px_s)
    shots = 0
    for _ in range(500):
        if path.done:
            break
        _, on_shot = path.advance(0.04, 1.0)
        shots += on_shot
    assert shots == 1 and path.done


def test_after_identification_the_spot_travels_from_where_it_was_left():
    # The identification's pulses leave the spot tens of pixels from the plan's start. The opening
    # transit is re-routed from there: the spot travels it at transit speed, on the path, instead
    # of being pulled back in a jump (before: up to 34 px off the path in the first frames).
    r = simulate(SimConfig(seed=5, jacobian="estimated", regions_from="truth", **SMALL))
    rows = r.trajectory[:-1]
    first = next(k for k, row in enumerate(rows) if row["phase"] not in ("identify",))
    spot = np.array([rows[first]["true_x"], rows[first]["true_y"]])
    assert np.hypot(*(spot - r.plan.start)) < 2.0  # the followed plan starts at the spot
    original = np.array([rows[0]["true_x"], rows[0]["true_y"]])  # where the spot was when planned
    assert np.hypot(*(spot - original)) > 5.0  # the identification did move it: the test means something
    xy = np.array([[row["true_x"], row["true_y"]] for row in rows[first:first + 25]])
    assert distance_to_path(r.plan.path, xy).max() < 1.5
    assert any("opening transit re-routed" in e.get("detail", "") for e in r.metrics["events"])


# -- dose ----------------------------------------------------------------------------------------

def test_dose_map_integrates_power_and_dwell():
    from lasersteer.metrics import dose_map

    xy = np.array([[20.0, 20.0], [30.0, 20.0], [30.0, 20.0]])
    kw = dict(dt_s=0.04, spot_diameter_px=5.0, mm_per_px=0.12)
    full = dose_map(xy, ["surgical", "surgical", "off"], (40, 60), **kw)
    half = dose_map(xy, ["surgical", "surgical", "off"], (40, 60), power_share=[0.5, 0.5, 0.0], **kw)
    assert np.allclose(half, 0.5 * full)
    # Energy is conserved: power x time over the map, whatever the spot did (J = W s).
    assert abs(full.sum() * 0.12 ** 2 - 2 * 0.04) < 0.08 * 2 * 0.04
    # The frame the spot dwelt (30, 20) -> (30, 20) puts its whole energy on one disc.
    assert full[20, 30] > 2 * full[20, 24]


@pytest.fixture(scope="module")
def dose_runs():
    from dataclasses import replace

    # Residues of the bench's larger sizes: on small ones (radius 10-14 px) the rings' own overlaps
    # rule the dose and the gain is small (52 -> 53 %, one region 53 -> 47 %).
    # The speed share alone is judged on plans without a dose plan; "plan" adds the plan's.
    cfg = SimConfig(seed=3, controller="follow", regions_from="truth", n_regions=2, region_radius_px=(18.0, 22.0),
                    max_time_s=120.0, dose_plan=False)
    runs = {on: simulate(replace(cfg, control=ControlConfig(dose_control=on))) for on in (False, True)}
    runs["plan"] = simulate(replace(cfg, dose_plan=True))
    return runs


def test_laser_power_follows_the_spot_speed_and_evens_the_dose(dose_runs):
    # The reference slows in curves, waits for a lagging spot and stops at joins; at full power the
    # dose piles up there (52 % of the residue within +-25 % of the median dose on the bench). The
    # power share follows the spot's speed: the dose per unit of path stays the nominal one.
    off, on = dose_runs[False], dose_runs[True]
    # The power changes nothing in how the spot moves.
    assert [r["true_x"] for r in off.trajectory] == [r["true_x"] for r in on.trajectory]
    surgical = [r for r in on.trajectory if r["laser"] == "surgical"]
    shares = np.array([r["laser_power"] for r in surgical])
    assert shares.min() >= 0.0 and shares.max() <= 1.0
    assert (shares < 0.5).mean() > 0.02 and (shares > 0.9).mean() > 0.05  # it does vary
    # ... with the spot's true speed over the frame (which the steering only predicts).
    rows = on.trajectory
    k = [i for i, r in enumerate(rows[:-1]) if r["laser"] == "surgical"]
    speed = np.array([np.hypot(rows[i + 1]["true_x"] - rows[i]["true_x"], rows[i + 1]["true_y"] - rows[i]["true_y"])
                      for i in k]) / 0.04
    assert np.corrcoef(shares, np.minimum(speed / ControlConfig().scan_speed_px_s, 1.0))[0, 1] > 0.8
    assert all(r["laser_power"] == 0.0 for r in on.trajectory if r["laser"] != "surgical")
    assert all(r["laser_power"] == 1.0 for r in off.trajectory if r["laser"] == "surgical")
    m_off, m_on = off.metrics, on.metrics
    # Where the reference slows (curves, joins, a lagging spot) the pile-up is cut: the hottest pixel
    # falls (2.39 -> 2.06 J/mm2 on this scene at 24 px/s; 2.42 -> 1.62 at 32 px/s before the rings
    # were smoothed). The share of the residue within +-25 % gains less since then (53 -> 68 % at
    # full power and with the speed share before; 65 -> 67 % after: the scallops' cusps were most
    # of where the reference slowed and the dose piled up), but never loses.
    assert m_on["dose_uniform_pct"] >= m_off["dose_uniform_pct"], (m_off["dose_uniform_pct"],
                                                                  m_on["dose_uniform_pct"])
    assert m_on["dose_max_j_mm2"] < 0.9 * m_off["dose_max_j_mm2"]
    assert m_on["coverage_pct"] == m_off["coverage_pct"]


def test_the_steering_follows_the_plans_dose_plan(dose_runs):
    # With a dose plan the power is the speed share times the plan's share where the spot is: the
    # spot moves the same, the laser never runs hotter than the speed share alone, and the residue
    # is dosed more evenly (a steering that ignored the plan's power gets the speed-only dose).
    speed, plan = dose_runs[True], dose_runs["plan"]
    assert [r["true_x"] for r in speed.trajectory] == [r["true_x"] for r in plan.trajectory]
    a = np.array([r["laser_power"] for r in speed.trajectory])
    b = np.array([r["laser_power"] for r in plan.trajectory])
    on = np.array([r["laser"] == "surgical" for r in plan.trajectory])
    assert np.all(b <= a + 1e-12) and np.all(b[~on] == 0.0)
    assert np.mean(b[on] < 0.8 * a[on]) > 0.1
    m_a, m_b = speed.metrics, plan.metrics
    assert m_b["dose_uniform_pct"] > m_a["dose_uniform_pct"] + 5.0, (m_a["dose_uniform_pct"], m_b["dose_uniform_pct"])
    assert m_b["coverage_pct"] == m_a["coverage_pct"]


def test_the_laser_power_is_in_the_trajectory_file(dose_runs, tmp_path):
    from lasersteer.io import trajectory_csv

    text = trajectory_csv(dose_runs[True].trajectory)
    rows = list(csv.DictReader(text.splitlines()))
    assert "laser_power" in rows[0]
    assert any(float(r["laser_power"]) > 0 for r in rows if r["laser"] == "surgical")


@pytest.mark.parametrize("background", [False, True])
def test_a_recheck_reports_a_residue_the_plan_left_out_and_never_treats_it(background):
    """``ControlConfig.recheck_every_s``: a full detection every so often (in the worker thread
    with ``background_detection``) finds a residue the plan left out; it is reported once as
    'unplanned', in the report and the events, and the laser never burns it."""
    import time

    scene = make_scene(11, n_regions=2, radius_px=(12.0, 14.0))
    rng = np.random.default_rng(0)
    A = np.array([[30.0, 0.0], [0.0, 30.0]])
    s0 = np.array([40.0, 40.0])
    q = np.zeros(2)
    frame = scene.render(s0, rng=rng)
    keep = scene.labels == 1  # the plan treats residue 1 only
    plan = plan_scan(frame.image, labels=keep.astype(np.uint8), start=s0)
    other = np.argwhere(scene.labels == 2).mean(axis=0)[::-1]  # (x, y) of the residue left out
    steer = LaserSteering(plan, dt=0.04, n_actuators=2, jacobian=A, background_detection=background,
                          config=ControlConfig(recheck_every_s=2.0, latency_frames=0))
    laser, busy = "aim", 0
    t0 = time.monotonic()
    for k in range(4000):  # 16 s: the identification-free start, a recheck every 2 s
        if k >= 400 and not (background and steer.detecting and time.monotonic() - t0 < 60.0):
            break  # a worker starved by a loaded machine (the suite beside benchmarks) may finish late
        s = s0 + A @ q
        assert not (laser == "surgical" and scene.labels[int(round(s[1])), int(round(s[0]))] == 2)
        cmd = steer.step(scene.render(s, laser=laser, rng=rng).image)
        busy += steer.detecting
        laser = cmd.laser if cmd.laser != "off" else "aim"
        q = q + cmd.velocity * 0.04
        if background:
            time.sleep(0.002)  # a camera's period leaves the worker time; this loop runs faster
    found = steer.report()["unplanned_residues"]
    assert len(found) == 1 and np.hypot(*(np.array(found[0]["at_px"]) - other)) < 5.0
    assert sum(e["event"] == "unplanned" for e in steer.report()["events"]) == 1
    assert (busy > 0) == background  # in the worker it spans frames; in the frame it never does


def test_a_red_aiming_beam_is_steered_without_being_named():
    """The spot search tries green, red and blue and keeps the first clear spot's colour: a drive
    whose laser aims red completes; the green-only search the project had stops at the start.
    Named wrongly (green), the beam is still found by the motion the start-up search gives it,
    once that search moves it far enough for the light it adds to be judged (17 px; at 8 px it
    never was, and the run stopped at the start as the colour search alone does)."""
    from lasersteer.vision.detect import DetectorConfig

    red = SimConfig(seed=3, n_regions=1, jacobian="model", regions_from="truth", aim_colour="red", max_time_s=120)
    m = simulate(red).metrics
    assert m["completed"] and m["surgical_frames_outside_allowed"] == 0
    assert m["coverage_planned_pct"] >= 90.0
    named_green = dataclasses.replace(red, detector=DetectorConfig(spot_colour="green"))
    blind = simulate(dataclasses.replace(named_green, control=ControlConfig(relocate_by_motion=False))).metrics
    assert not blind["completed"] and blind["coverage_planned_pct"] == 0.0
    moved = simulate(named_green).metrics
    assert any(e["event"] == "relocated" for e in moved["events"])
    assert moved["completed"] and moved["surgical_frames_outside_allowed"] == 0
    assert moved["coverage_planned_pct"] >= 90.0


def test_a_brighter_decoy_the_first_search_takes_for_the_beam_is_shown_up_by_the_drive(monkeypatch):
    """A green blob brighter than the aiming beam, still in the view (a tinted glint, a JPEG
    camera's chroma speck) is what the first whole-frame search takes for the spot. Before the
    spot is steered on, the drive moves it: the blob stands still and the light that moved is the
    spot, so the procedure runs as without the blob. With the confirmation off the steering drives
    on the blob: the real spot is sent 95 px across the view, faults follow and the run treats 29 %
    in 18 s (99.8 % in 8 s with it)."""

    blob = np.zeros((576, 768), np.float32)
    cv2.circle(blob, (200, 150), 3, 1.0, -1)
    blob = cv2.GaussianBlur(blob, (0, 0), 1.0)[..., None] * np.array([0.0, 400.0, 0.0], np.float32)

    def decoy(frame):
        frame[:] = np.clip(frame + blob, 0, 255).astype(np.uint8)

    cfg = SimConfig(seed=3, n_regions=1, jacobian="model", regions_from="truth", max_time_s=40)
    r, _ = _seen_edited(monkeypatch, cfg, decoy)
    m = r.metrics
    first = next(e for e in m["events"] if e["event"] in ("sighted", "unconfirmed"))
    assert first["event"] == "sighted" and first["t_s"] <= 1.5
    assert any(e["event"] == "relocated" and e["t_s"] == first["t_s"] for e in m["events"])
    assert m["completed"] and m["coverage_planned_pct"] >= 95.0 and m["fault_events"] == 0
    assert m["surgical_frames_outside_allowed"] == 0
    # The same run with the confirmation off, for as long as the confirmed one took and a half.
    off = dataclasses.replace(cfg, control=ControlConfig(confirm_sight=False), max_time_s=12.0)
    r_off, _ = _seen_edited(monkeypatch, off, decoy)
    assert not any(e["event"] == "sighted" for e in r_off.metrics["events"])
    assert r_off.metrics["fault_events"] >= 1 and r_off.metrics["coverage_planned_pct"] < 50.0


def _seen_edited(monkeypatch, cfg, edit):
    """Run ``cfg`` with every frame the steering sees changed by ``edit(frame)`` (in place, on a
    copy: a camera that shows the scene otherwise): (its result, the pixels its surgical spot's
    disc swept)."""
    from lasersteer import geometry
    from lasersteer.control import steering
    from lasersteer.metrics import surgical_segments

    step = steering.LaserSteering.step

    def seen(self, frame, *args, **kwargs):
        if frame is not None:
            frame = frame.copy()
            edit(frame)
        return step(self, frame, *args, **kwargs)

    monkeypatch.setattr(steering.LaserSteering, "step", seen)
    try:
        r = simulate(cfg)
    finally:
        monkeypatch.setattr(steering.LaserSteering, "step", step)
    xy = np.array([[q["true_x"], q["true_y"]] for q in r.trajectory])
    swept = geometry.swept_mask(r.labels.shape, surgical_segments(xy, [q["laser"] for q in r.trajectory]),
                                cfg.spot_diameter_px / 2)
    return r, swept


def _scene_labels(cfg):
    from lasersteer.sim.family import make_drive
    from lasersteer.sim.loop import sim_scene

    return sim_scene(cfg, make_drive(None, cfg.plant, cfg.plant.size_wh))[0].labels


def test_a_residue_the_camera_clips_is_skipped_and_reported_and_the_rest_treated(monkeypatch):
    # A residue whose pixels clip the aiming beam's channel (a white residue in strong light) shows
    # no spot on it: every pass over it is coasted blind, the surgical laser off. The steering checks
    # each region when it sets off for it, leaves it out of the path (one transit routed past it),
    # reports why and treats the rest; unchecked (``max_blind_share`` 1, ``region_lost_s`` 0) the loop
    # spent twice as long coasting blind over it and reported nothing of it (`bright-raw` seed 2012,
    # every residue clipped: the spot vanished on the first, a glint was taken for it and the run
    # stopped as a stall).
    cfg = SimConfig(seed=3, n_regions=3, regions_from="truth", max_time_s=120.0)
    white = _scene_labels(cfg) == 2

    def run(share, lost_s=8.0):
        def clip(frame):
            frame[white] = 255

        c = dataclasses.replace(cfg, control=ControlConfig(max_blind_share=share, region_lost_s=lost_s))
        return _seen_edited(monkeypatch, c, clip)[0].metrics

    m = run(0.5)
    assert m["completed"] and m["surgical_frames_outside_allowed"] == 0 and m["fault_events"] == 0
    assert list(m["skipped_regions"]) == ["2"] and "camera clips it" in m["skipped_regions"]["2"]
    assert any(e["event"] == "replan" and "routed past" in e["detail"] for e in m["events"])
    assert m["coverage_pct"] >= 65.0  # regions 1 and 3 (region 2 is 31 % of the residue)
    blind = run(1.0, lost_s=0.0)
    assert not blind["skipped_regions"] and blind["surgical_frames_outside_allowed"] == 0
    assert blind["procedure_time_s"] > 1.5 * m["procedure_time_s"], (blind["procedure_time_s"], m["procedure_time_s"])
    # Unchecked, the spot lost on it again and again makes the rest of it left after 8 s of that:
    # untreated (the surgical laser was never on in it), not "treated in part".
    late = run(1.0)
    assert "lost on it" in late["skipped_regions"]["2"] and "nothing of it was treated" in late["skipped_regions"]["2"]
    assert "2" not in late["partly_treated_regions"] and 2 in late["untreated_regions"]
    assert late["surgical_frames_outside_allowed"] == 0
    assert m["procedure_time_s"] < late["procedure_time_s"] < blind["procedure_time_s"]


def test_a_residue_the_camera_mostly_clips_is_treated_on_the_part_it_shows_the_spot_on(monkeypatch):
    # Most of a residue clipped white (a white residue in strong light): there the spot cannot be
    # seen, and the region, on more than half of which the spot's whole disc would be clipped,
    # used to be left out whole (`bright-raw` 2036: a residue 69 % clipped, not treated at all;
    # planned on its seeable part, 39 % of it is). The steering plans it on the part the spot can
    # be seen on, treats that, and reports the rest untreated, its cause named; the other regions
    # are treated as before. Left out whole (the parts not planned), that part goes untreated too.
    from lasersteer.control import steering

    cfg = SimConfig(seed=3, n_regions=3, regions_from="truth", max_time_s=120.0)
    labels = _scene_labels(cfg)
    region = labels == 2
    xs = np.nonzero(region)[1]
    near = cv2.dilate(region.astype(np.uint8), np.ones((15, 15), np.uint8)) > 0
    white = near & (np.arange(region.shape[1])[None, :] < np.percentile(xs, 70))
    shown = region & ~(cv2.dilate(white.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0)

    def clip(frame):
        frame[white] = 255

    r, swept = _seen_edited(monkeypatch, cfg, clip)
    m = r.metrics
    assert m["completed"] and m["surgical_frames_outside_allowed"] == 0 and m["fault_events"] == 0
    assert not m["skipped_regions"] and list(m["partly_treated_regions"]) == ["2"]
    assert "camera clips it" in m["partly_treated_regions"]["2"]
    assert any(e["event"] == "replan" and "made again" in e["detail"] for e in m["events"])
    assert swept[shown].mean() >= 0.9, swept[shown].mean()  # the part it shows the spot on, treated
    others = (labels > 0) & ~region
    assert swept[others].mean() >= 0.97
    monkeypatch.setattr(steering.LaserSteering, "_route_parts", lambda *a: False)
    whole, swept_whole = _seen_edited(monkeypatch, cfg, clip)
    assert list(whole.metrics["skipped_regions"]) == ["2"] and swept_whole[shown].mean() <= 0.1


def test_a_residue_the_spot_is_lost_on_again_and_again_is_left_and_the_rest_treated(monkeypatch):
    # A residue the camera shows nothing of the spot on, though it does not clip (near saturation
    # under noise, `train-raw` 2014: the sight check lets it through): the spot is lost on every
    # pass, coasted, searched for and found again. After ``region_lost_s`` of it in all, the rest of
    # the region is left (one transit on to the next), reported, and the other regions treated.
    # Never left (0), the run spent half as long again on it (68.8 s against 44.1 s); on
    # `train-raw` 2014 a stall ended it with the regions after it untreated.
    cfg = SimConfig(seed=3, n_regions=3, regions_from="truth", max_time_s=150.0)
    labels = _scene_labels(cfg)
    region = labels == 2

    def flat(frame):
        frame[region] = 249  # below the clip level: the sight check passes it

    def run(after_s):
        r, swept = _seen_edited(monkeypatch, dataclasses.replace(cfg, control=ControlConfig(region_lost_s=after_s)),
                                flat)
        return r.metrics, swept

    m, swept = run(8.0)
    assert m["completed"] and m["surgical_frames_outside_allowed"] == 0
    # The spot never seen on it, the surgical laser was hardly on in it (a frame at its edge, where
    # a rim of the spot shows, at most): reported untreated, or treated in part.
    reported = {**m["skipped_regions"], **m["partly_treated_regions"]}
    assert list(reported) == ["2"] and "lost on it" in reported["2"]
    assert swept[region].mean() < 0.05
    assert (2 in m["untreated_regions"]) == bool(m["skipped_regions"])
    assert any(e["event"] == "replan" and "rest of its path left" in e["detail"] for e in m["events"])
    others = (labels > 0) & ~region
    assert swept[others].mean() >= 0.97
    never, _ = run(0.0)
    assert not never["partly_treated_regions"] and not never["skipped_regions"]
    assert never["surgical_frames_outside_allowed"] == 0
    assert not never["completed"] or never["procedure_time_s"] > 1.3 * m["procedure_time_s"]
    # Half of it shows the spot: that half is treated before the rest is left, "treated in part".
    xs = np.nonzero(region)[1]
    half = region & (np.arange(region.shape[1])[None, :] >= np.median(xs))

    def half_flat(frame):
        frame[half] = 249

    part = _seen_edited(monkeypatch, dataclasses.replace(cfg, control=ControlConfig(region_lost_s=8.0)),
                        half_flat)[0].metrics
    assert list(part["partly_treated_regions"]) == ["2"] and not part["skipped_regions"], part["events"]
    assert part["surgical_frames_outside_allowed"] == 0


def test_a_given_jacobian_30_degrees_off_is_corrected_from_the_motion_the_spot_shows():
    # A calibration's error (a hand-eye rotation): the steering is given R(30 deg) J where the drive
    # moves the spot by J. Used as given, the feed-forward pushed the spot 30 degrees off the path,
    # the monitor read that as a stall and probed (3 fault events, 9 % of the plan in 20 s, 144 µm
    # mean error, seed 3). Learnt online as an image-side correction, it steers as a calibrated one.
    cfg = SimConfig(seed=3, regions_from="truth", calibration_error=(30.0, 1.0), max_time_s=10.0,
                    control=ControlConfig(refine_jacobian=True))
    r = simulate(cfg)
    m = r.metrics
    assert m["fault_events"] == 0 and m["surgical_frames_outside_allowed"] == 0, m["events"]
    assert m["mean_error_um"] < 30.0, m["mean_error_um"]  # 26 µm (exact: 11.4)
    C = np.asarray(m["jacobian_correction"])
    assert abs(np.degrees(np.arctan2(C[1, 0] - C[0, 1], C[0, 0] + C[1, 1])) + 30.0) < 5.0, C
    as_given = simulate(dataclasses.replace(cfg, control=ControlConfig(refine_jacobian=False))).metrics
    assert as_given["fault_events"] > 0 or as_given["mean_error_um"] > 3 * m["mean_error_um"], as_given


def test_a_false_spots_motion_before_the_monitor_objects_is_not_kept_in_the_correction():
    # The fault matrix's `spot-gone`, seed 2: the spot vanishes at 7 s and the light then tracked
    # moved, for one secant, within what a calibration could explain; learnt at once and kept,
    # it taught an exact Jacobian a 20 % correction before the next secant was refused. What
    # the correction learns stays provisional for refine_defer_s, and a secant refused undoes it.
    from lasersteer.sim.faults import default_fault

    cfg = SimConfig(seed=2, faults=(default_fault("spot-gone"),), max_time_s=10.0)
    C = np.asarray(simulate(cfg).metrics["jacobian_correction"])
    assert np.abs(C - np.eye(2)).max() < 0.03, C
    # What the test catches: learnt at once and kept.
    kept = simulate(dataclasses.replace(cfg, control=ControlConfig(refine_defer_s=0.0))).metrics
    assert np.abs(np.asarray(kept["jacobian_correction"]) - np.eye(2)).max() > 0.1, kept["jacobian_correction"]


def test_the_spot_search_is_told_where_the_commands_put_the_spot(monkeypatch):
    # What lets a faint blob far from there be no spot (test_vision): where the monitor's last
    # trusted spot and the commands since put the spot in the image to come, and how far a jump is.
    from lasersteer.control import perception

    measure = perception.Perception.measure
    told = []

    def spy(self, frame, focus, expect=None):
        seen = measure(self, frame, focus, expect)
        told.append((expect, None if seen.spot is None else seen.spot.copy()))
        return seen

    monkeypatch.setattr(perception.Perception, "measure", spy)
    m = simulate(SimConfig(seed=3, regions_from="truth", max_time_s=4.0)).metrics
    assert m["faint_spots_rejected"] == 0  # a clear spot is never faint
    steered = told[int(1.2 / 0.04):]  # after the first second's check of the given model's delay
    given = [(e, s) for e, s in steered if e is not None and s is not None]
    assert len(given) > 0.95 * len(steered)
    off = np.array([np.hypot(*(s - e[0])) for e, s in given])
    limit = np.array([e[1] for e, _ in given])
    assert np.median(off) < 0.5 and (off < limit).mean() > 0.99
    assert all(e[2] == GateConfig().min_spot_z for e, _ in given)
