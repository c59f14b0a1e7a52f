"""The plant family (issue: steering on a robot it was not tuned on) and what the steering does
with a drive that cannot reach, or stalls."""

import numpy as np
import pytest

from lasersteer.sim import FAMILY_REPORT_SEEDS, FAMILY_TUNE_SEEDS, DriveConfig, Fault, SimConfig, sample_drive, simulate
from lasersteer.sim.family import make_drive
from lasersteer.sim.plant import PlantConfig

QUICK = dict(seed=3, n_regions=1, region_radius_px=(12.0, 14.0), regions_from="truth", max_time_s=120.0)


def test_family_members_are_reproducible_and_span_the_ranges():
    assert sample_drive(17) == sample_drive(17)
    assert sample_drive(17) != sample_drive(18)
    drives = [sample_drive(s) for s in range(200)]
    n = {d.n_actuators for d in drives}
    assert min(n) == 2 and max(n) == 9
    gains = np.concatenate([np.hypot(*np.asarray(d.columns_px)) for d in drives])
    assert gains.max() / gains.min() > 10.0
    lags = [d.lag_s for d in drives]
    assert min(lags) < 0.02 and 0.1 < max(lags) <= 0.12
    assert {d.latency_frames for d in drives} == {1, 2, 3}
    # Tuning and reporting never share a member.
    assert not set(FAMILY_TUNE_SEEDS) & set(FAMILY_REPORT_SEEDS)


def test_the_panda_is_a_member_of_the_family():
    d = make_drive(DriveConfig(kind="panda"), PlantConfig(), PlantConfig().size_wh)
    assert d.n_actuators == 9


@pytest.mark.parametrize("member", [0, 1])
def test_a_fault_free_run_on_a_family_member_completes_without_faults(member):
    # Told only the declared velocity limits: the identification measures the rest.
    r = simulate(SimConfig(drive=sample_drive(member), jacobian="estimated", **QUICK))
    m = r.metrics
    assert m["completed"], m["stop_reason"]
    assert m["fault_events"] == 0, m["faults"]
    assert m["surgical_frames_outside_allowed"] == 0
    assert m["coverage_pct"] > 95.0
    assert m["identified_delay_frames"] is not None


def test_a_region_out_of_reach_is_skipped_and_the_rest_treated():
    # Seed 3's two residues: region 1 at (396, 389), region 2 at (172, 527) px, the spot starts
    # at the view's centre (384, 288). The first actuator can move it only +-80 px in x.
    drive = DriveConfig(columns_px=((40.0, 0.0), (0.0, 40.0)), max_rate=(4.0, 4.0), limits=((-2.0, 2.0), (-6.0, 6.0)))
    cfg = dict(QUICK, n_regions=2, region_radius_px=(10.0, 14.0), max_time_s=200.0)
    m = simulate(SimConfig(drive=drive, jacobian="estimated", **cfg)).metrics
    assert m["completed"], m["stop_reason"]
    assert m["untreated_regions"] == [2]
    assert any(e["event"] == "skip-region" and "reach" in e["detail"] for e in m["events"])
    assert m["surgical_frames_outside_allowed"] == 0
    assert m["total_time_s"] < 60.0  # it does not strain after the unreachable region
    # Region 1 (about half the residue here) is treated.
    assert m["coverage_pct"] > 45.0


@pytest.mark.parametrize("seed", [3, 2, 5])
def test_a_true_stall_still_stops_the_procedure(seed):
    # The probe that finds a stall holds the spot still, and the actuation fault clears in those
    # frames: counted from the fault alone, the count restarted every 1.6 s, and only a lucky seed
    # (this test's 3, once) reached 8 s before the time limit. A stall a probe has found lasts
    # until the spot follows again.
    m = simulate(SimConfig(faults=(Fault("stall", 2.0, 1e9, 0.0),), **dict(QUICK, seed=seed))).metrics
    assert not m["completed"]
    assert "not followed the commands" in m["stop_reason"]
    assert m["total_time_s"] < 15.0  # the stall began at 2 s: stopped 8 s after the first fault
    assert m["surgical_frames_outside_allowed"] == 0


def test_a_stall_that_leaves_the_spot_just_short_of_the_reference_stops_the_procedure():
    # Seed 1's stall leaves the spot 0.6 px short of a scan reference the gate's refusal holds; the
    # commands push it 0.6 px a frame, and the short window's floor (six innovation scales) rose
    # with that excess, learnt as noise: 0.15 -> 0.6 px in 8 s, no fault, the reference waited for
    # good. The push window asks no such floor.
    from lasersteer.control import MonitorConfig

    cfg = dict(QUICK, seed=1, max_time_s=30.0)
    stall = (Fault("stall", 3.0, 1e9, 0.0),)  # 3 s: 2 s after the start-up's confirmation of the spot
    m = simulate(SimConfig(faults=stall, **cfg)).metrics
    assert "not followed the commands" in (m["stop_reason"] or "")
    assert m["total_time_s"] < 15.0
    assert m["surgical_frames_outside_allowed"] == 0
    # Without the push window the account of commanded motion the spot did not show (which holds
    # the drive still beyond four spot diameters) still stops it; without both it is the case it was.
    from lasersteer.control import ControlConfig

    no_push = MonitorConfig(push_min_px=1e9)
    one = simulate(SimConfig(faults=stall, monitor=no_push, **cfg)).metrics
    assert "not followed the commands" in (one["stop_reason"] or "") and one["total_time_s"] < 15.0
    blind = simulate(SimConfig(faults=stall, monitor=no_push, control=ControlConfig(unfollowed_spots=1e9),
                               **cfg)).metrics
    assert blind["stop_reason"].startswith("time limit") and blind["fault_events"] == 0


def test_a_stall_that_ends_before_its_probe_is_not_taken_for_a_target_out_of_reach():
    # Seed 1, a 2 s stall from 3 s (4 s now): the fault's count outlasts the stall (the push window still
    # holds the stalled frames), the probe comes after the drive works again, and the spot it backs
    # off comes back: the probe called the target out of reach and skipped the only region (39 %
    # treated). Now the probe also takes the spot on past where it was stuck, and a drive that
    # does so has recovered.
    # (From 4 s: the start-up's confirmation of the spot takes the first second.)
    m = simulate(SimConfig(faults=(Fault("stall", 4.0, 2.0, 0.0),), **dict(QUICK, seed=1))).metrics
    assert m["completed"], m["stop_reason"]
    assert m["untreated_regions"] == []
    # Either the probe finds the drive following again, or the fault clears before a probe is due
    # (it lasts 0.96 s of the probe's 1 s since the gate allows for the play's either side).
    probes = [e["detail"] for e in m["events"] if e["event"] == "probe"]
    assert any("follows again" in p for p in probes) or (
        not probes and any(e["event"] == "cleared" and e["detail"] == "actuation" for e in m["events"]))
    assert m["coverage_pct"] > 95.0
    assert m["surgical_frames_outside_allowed"] == 0


def test_a_frame_without_an_answer_does_not_end_the_identification():
    # Over ROS a frame whose command came late carries no phase ("paused"); the first such frame
    # ended the identification at frame 0 and the procedure time took the identification in.
    from lasersteer.metrics import score_run

    r = simulate(SimConfig(drive=sample_drive(2), jacobian="estimated", **QUICK))
    m = r.metrics
    assert m["identification_time_s"] > 1.0
    rows = [dict(row) for row in r.trajectory]
    n_id = sum(1 for row in rows if row["phase"] == "identify")
    rows[0]["phase"] = rows[n_id // 2]["phase"] = "paused"
    kw = dict(spot_diameter_px=r.plan.spot_diameter_px, mm_per_px=r.plan.mm_per_px, dt_s=0.04)
    again, _ = score_run(r.plan, rows, r.labels, **kw)
    assert again["identification_time_s"] == pytest.approx(m["identification_time_s"])
    assert again["procedure_time_s"] == pytest.approx(m["procedure_time_s"])


def test_the_identification_reads_a_small_friction_to_a_tenth_of_a_grid_step():
    # A friction of 0.004 units/s at pulse rates of 0.25-0.5 units/s (the Panda tool's wires):
    # a grid in steps of 2 % of the rate read it as 0.005 or 0 (and the follower lagged on every
    # ring); the fit refines around its best coarse value.
    from lasersteer.control.jacobian import _pulse_traces, fit_gain_friction_lag

    rates = np.array([0.25, 0.25, 0.5, 0.5])
    true = _pulse_traces(rates, np.array([0.004]), np.array([0.03]), 2, 0.04, 12)[0, 0]  # (P, frames)
    g, f, lag = fit_gain_friction_lag(rates, list(600.0 * true), 2, 0.04)
    assert abs(f - 0.004) < 0.0005
    assert abs(g - 600.0) < 0.02 * 600.0
    assert abs(lag - 0.03) <= 0.01


def _identify_with_missed_periods(seed: int, miss: float, told: bool) -> float:
    """Worst relative error of an identified column's gain on a drive whose controller misses
    ``miss`` of its periods (the drive holds the last command a period longer); ``told``: the
    identification is told which frames came a period late (as the stamps tell the steering)."""
    from lasersteer.control.jacobian import Identification
    from lasersteer.sim.family import LinearDrive

    cfg = DriveConfig(columns_px=((40.0, 5.0), (-6.0, 35.0)), lag_s=0.03, stiction=(0.02, 0.02), latency_frames=1)
    drive = LinearDrive(cfg, rng=np.random.default_rng(seed))
    rng = np.random.default_rng(seed + 1)
    ident = Identification(2, 0.04, cfg.max_rate)
    history = [drive.spot_px().copy()]
    v, late = np.zeros(2), False
    for _ in range(3000):
        if ident.finished:
            break
        if rng.uniform() < miss:
            drive.apply(v, 0.04)
            history.append(drive.spot_px().copy())
            late = True
            continue
        v = ident.step(history[max(0, len(history) - 1 - cfg.latency_frames)] + rng.normal(0, 0.05, 2), irregular=late and told)
        late = False
        drive.apply(v, 0.04)
        history.append(drive.spot_px().copy())
    assert ident.finished
    J, A = ident.result.jacobian, drive.model_jacobian()
    return float(np.max(np.abs(np.linalg.norm(J, axis=0) / np.linalg.norm(A, axis=0) - 1)))


def test_the_identification_measures_again_a_pulse_a_late_command_stretched():
    # A free-running node on a loaded machine answers some frames a period late: the pulse it
    # meant for one period lasts two, and the identification read the gain 44-212 % too high.
    errors = [_identify_with_missed_periods(s, 0.2, told=True) for s in range(4)]
    assert max(errors) < 0.06
    broken = [_identify_with_missed_periods(s, 0.2, told=False) for s in range(4)]
    assert max(broken) > 0.3  # the same drives, not told: the test can fail


def _identify_at(frame_rate_hz: float, pulse_s: float | None = None, cfg: DriveConfig | None = None, **kw):
    """The identification of one drive (by default: friction, play, lag, 3 frames of camera
    latency) at a frame rate."""
    from lasersteer.control.jacobian import Identification
    from lasersteer.sim.family import LinearDrive

    cfg = cfg or DriveConfig(columns_px=((10.0, 1.5), (-2.0, 12.0)), lag_s=0.053, stiction=(0.34, 0.30),
                             backlash=(0.07, 0.25), max_rate=(8.8, 9.5), latency_frames=3)
    drive = LinearDrive(cfg, rng=np.random.default_rng(0))
    rng = np.random.default_rng(1)
    dt = 1.0 / frame_rate_hz
    ident = Identification(cfg.n_actuators, dt, cfg.max_rate, **({} if pulse_s is None else {"pulse_s": pulse_s}), **kw)
    history = [drive.spot_px().copy()]
    for _ in range(20000):
        if ident.finished:
            break
        v = ident.step(history[max(0, len(history) - 1 - cfg.latency_frames)] + rng.normal(0, 0.03, 2))
        drive.apply(v, dt)
        history.append(drive.spot_px().copy())
    assert ident.finished
    return ident.result, cfg


def test_a_slow_camera_s_delay_is_measured_not_cut_at_a_quarter_second():
    # A camera of 6 frames' latency at 25 frames/s (240 ms; a loop of 7 with the drive's frame):
    # read as 6 frames, the longest tried before, every family run on it failed at the time limit.
    cfg = DriveConfig(columns_px=((30.0, 4.0), (-3.0, 28.0)), lag_s=0.03, stiction=(0.05, 0.05), latency_frames=6)
    res, _ = _identify_at(25.0, cfg=cfg)
    assert res.delay_frames == 7
    J, A = res.jacobian, np.asarray(cfg.columns_px)
    assert np.max(np.abs(np.linalg.norm(J, axis=0) / np.linalg.norm(A, axis=0) - 1)) < 0.1
    before, _ = _identify_at(25.0, cfg=cfg, max_delay_s=0.24)
    assert before.delay_frames <= 6  # the limit as it was: the test can fail


@pytest.mark.parametrize("frame_rate_hz", [25.0, 60.0])
def test_the_identification_measures_friction_and_play_whatever_the_frame_rate(frame_rate_hz):
    # A one-frame pulse at 60 frames/s moves the spot, and loses to friction, 2.4x less than at
    # 25: family member 4702's friction read as none and as play there, and its loop chattered
    # at 0.66 px of error (0.22 px at 25 frames/s). Pulses are held a time, not a frame.
    res, cfg = _identify_at(frame_rate_hz)
    assert np.allclose(res.stiction, cfg.stiction, rtol=0.25), res.stiction
    assert np.allclose(res.backlash, cfg.backlash, rtol=0.35, atol=0.02), res.backlash
    assert abs(res.lag_s - cfg.lag_s) <= 0.02
    if frame_rate_hz == 60.0:
        broken, _ = _identify_at(frame_rate_hz, pulse_s=1.0 / frame_rate_hz)  # one-frame pulses, as before
        assert not np.allclose(broken.stiction, cfg.stiction, rtol=0.25), broken.stiction


@pytest.mark.parametrize("frame_rate_hz", [25.0, 60.0])
def test_a_slow_drive_s_play_is_measured_after_its_tail_not_during_it(frame_rate_hz):
    # A 120 ms lag: a pulse's tail creeps on for half a second. Cut short, it crept into the next
    # pulse, so that reversals looked shorter and clean pulses longer than they were, and their
    # difference overstated the play (family member 4772 at 60 frames/s: 0.39 units read for 0.28,
    # compensated in full, and the loop chattered to the time limit); a reversal cut before the
    # spot had moved at all read friction as play. And plays under 15 % of a pulse were dismissed
    # (0.5 px on a 54 px/unit actuator). Before the fix this drive (five of 4772's seven actuators)
    # read 0.0 for 0.89 px and for 0.50 px at 25 frames/s, and 1.06 px for 0.89 at 60.
    cfg = DriveConfig(columns_px=((-31.6, 6.8, -1.93, -15.8, -22.4), (-3.1, 4.2, -2.49, 23.2, -48.6)), lag_s=0.119,
                      stiction=(0.07, 0.0, 0.336, 0.0, 0.0), backlash=(0.058, 0.258, 0.284, 0.0, 0.0094),
                      max_rate=(7.8, 33.0, 58.5, 8.8, 4.76), latency_frames=2)
    res, _ = _identify_at(frame_rate_hz, cfg=cfg)
    gain = np.hypot(*np.asarray(cfg.columns_px).reshape(2, -1))
    seen_px, true_px = res.backlash * np.hypot(*res.jacobian), np.asarray(cfg.backlash) * gain
    assert np.all(np.abs(seen_px - true_px) <= 0.15 * true_px + 0.12), (seen_px, true_px)
    # Each clean pulse follows one whose input still moves (1 % of it after the wait): left in its
    # trace, that tail read the frictionless actuators' gains 0.9-1.5 % high at 60 frames/s.
    # (At 25 frames/s it is 0.7 % at most, too near the noise to test.)
    if frame_rate_hz == 60.0:
        frictionless = np.asarray(cfg.stiction) == 0.0
        rel = np.hypot(*res.jacobian)[frictionless] / gain[frictionless] - 1.0
        assert np.all(np.abs(rel) < 0.006), rel


@pytest.mark.parametrize("frame_rate_hz", [25.0, 60.0])
def test_friction_is_told_by_what_it_takes_through_the_lag_not_over_the_pulse_alone(frame_rate_hz):
    # Through 99 ms of lag a pulse's motion lasts several lags, and friction takes its share all
    # that time. Counted over the pulse's own frames, the friction of three weak actuators of family
    # member 4819 lost less than the noise could tell, was refitted as none, and the gain took the
    # loss: 4.1 px/unit read for 8.4, 3.6 for 4.7 at 60 frames/s, and the loop chattered to the
    # time limit. Here four of 4819's eight actuators, with less noise than 4819's camera: before
    # the fix the last read 3.7 px/unit for 4.7 at 25 frames/s and 3.6 at 60, its friction none.
    cfg = DriveConfig(columns_px=((50.05, 3.66, 1.31, 3.12), (47.22, -3.25, 8.29, -3.55)), lag_s=0.0988,
                      stiction=(0.0, 1.192, 0.425, 0.388), backlash=(0.0, 0.579, 0.333, 0.376),
                      max_rate=(3.81, 47.44, 12.57, 20.77), latency_frames=2)
    res, _ = _identify_at(frame_rate_hz, cfg=cfg)
    gain = np.hypot(*np.asarray(cfg.columns_px).reshape(2, -1))
    assert np.allclose(np.hypot(*res.jacobian), gain, rtol=0.15), np.hypot(*res.jacobian)
    assert np.allclose(res.stiction[1:], cfg.stiction[1:], rtol=0.3), res.stiction
    assert res.stiction[0] * gain[0] < 0.5  # px/s: the strong, frictionless one stays frictionless


def test_a_play_learnt_after_the_drive_moved_starts_at_the_edge_its_motor_pushed_it_to():
    # The identification measures the play while the drive model runs without one. Adopted with
    # the output in the middle of its play, the model expected the first motion either way to
    # cross half of it, and the inverse added that half as a jump: family member 4866 (3 px of
    # play), already at that edge, ran ahead by it and raised an actuation fault 0.2 s into the
    # procedure.
    from lasersteer.control.drive import DriveModel

    model = DriveModel(2, 0.04, delay_frames=1)
    for _ in range(5):
        model.push(np.array([1.0, -1.0]))
    model.configure(backlash=np.array([0.2, 0.2]))
    # Onwards, the outputs follow at once and the inverse asks for no more than the motion.
    assert np.allclose(model.preview(np.array([1.0, -1.0])), [0.04, -0.04])
    assert np.allclose(model.command_for(np.array([1.0, -1.0])), [1.0, -1.0])
    # Back, each crosses the whole play (0.2) first.
    assert np.allclose(model.preview(np.array([-1.0, 1.0])), 0.0)


def test_a_faster_camera_steers_as_well_as_the_papers_25_frames_per_second():
    # The same drive seen at 60 frames/s: with one-frame pulses its identification lost an
    # actuator ("no two actuators that move the spot in different directions") and the
    # procedure did not start; family member 4702 chattered at 0.66 px (0.22 at 25 frames/s).
    drive = DriveConfig(columns_px=((10.0, 1.5), (-2.0, 12.0)), lag_s=0.053, stiction=(0.34, 0.30),
                        backlash=(0.07, 0.25), max_rate=(8.8, 9.5), latency_frames=3, rate_noise=0.01)
    for frame_rate_hz in (25.0, 60.0):
        m = simulate(SimConfig(drive=drive, jacobian="estimated", plant=PlantConfig(frame_rate_hz=frame_rate_hz),
                               **QUICK)).metrics
        assert m["completed"], (frame_rate_hz, m["stop_reason"])
        assert m["mean_error_px"] < 0.2, (frame_rate_hz, m["mean_error_px"])
        assert m["coverage_pct"] > 98.0 and m["surgical_frames_outside_allowed"] == 0


def test_a_procedure_whose_controller_misses_periods_still_completes():
    # A tenth of the periods missed (a loaded machine): the stamps tell the steering, whose model
    # runs the held command on; told the wrong drive behaviour ("zero"), it mispredicts the spot.
    from lasersteer.control.steering import ControlConfig

    def run(mode):
        return simulate(SimConfig(drive=sample_drive(2), jacobian="estimated", missed_periods=0.1,
                                  control=ControlConfig(missed_period_drive=mode), **QUICK))

    r = run("hold")
    m = r.metrics
    assert m["completed"], m["stop_reason"]
    assert m["surgical_frames_outside_allowed"] == 0
    assert m["fault_events"] == 0 and m["mean_error_um"] < 40.0
    assert sum(1 for row in r.trajectory if row.get("missed")) > 10
    wrong = run("zero").metrics
    # (Its mispredictions used to show as spot-lost faults too; a spot unseen in a glint is no
    # longer one, and the error is what is left: 44 µm against 27 on this member with Broyden's
    # update; with the Kalman update 46 against 34, and the run does not complete. Scenes 4 and 5:
    # 60 against 30 and 73 against 32.)
    assert (not wrong["completed"] or wrong["fault_events"] >= 3
            or wrong["mean_error_um"] > 1.4 * m["mean_error_um"])


def test_an_unknown_missed_period_behaviour_or_jacobian_update_is_named():
    from lasersteer.control.steering import ControlConfig, LaserSteering
    from lasersteer.errors import LaserSteerError
    from lasersteer.planning.plan import plan_from_regions
    from lasersteer.regions import regions_from_labels

    lab = np.zeros((576, 768), np.uint8)
    lab[280:300, 380:400] = 1
    plan = plan_from_regions(regions_from_labels(lab), (300.0, 200.0), (768, 576))
    with pytest.raises(LaserSteerError, match="missed_period_drive"):
        LaserSteering(plan, config=ControlConfig(missed_period_drive="coast"))
    with pytest.raises(LaserSteerError, match="jacobian_update must be 'kalman' or 'broyden'"):
        LaserSteering(plan, config=ControlConfig(jacobian_update="rls"))


def test_a_spot_the_identification_lost_in_a_glint_is_stepped_out_of_it():
    # Family member 3010: the undo of a pulse fell short by the drive's lag onto the glint that had
    # hidden the spot, and the identification waited blind until the time limit (0 % treated).
    seed = 3010
    r = simulate(SimConfig(seed=seed, n_regions=3 + seed % 3, jacobian="estimated", regions_from="truth",
                           drive=sample_drive(seed, panda_share=0.1), max_time_s=75.0))
    phases = [row["phase"] for row in r.trajectory]
    assert "identify" in phases and phases[-2] != "identify"
    assert r.metrics["identification_time_s"] < 70.0


def test_an_identification_that_never_sees_the_spot_again_gives_up_and_says_why():
    from lasersteer.control.jacobian import Identification

    ident = Identification(2, 0.04, (4.0, 4.0), give_up_s=2.0)
    for k in range(6):
        ident.step(np.array([400.0, 300.0]))
    ident.step(np.array([400.0, 300.0]))  # the first pulse goes out
    for _ in range(200):
        ident.step(None)
    assert not ident.finished and ident.failed and "not seen for 2 s" in ident.failed


def test_a_frame_that_arrives_late_counts_as_a_missed_period():
    # Over ROS on a loaded machine the stamps can be regular while the frames arrive late: the
    # answer then reaches the drive late, which the arrival time (received_s) tells.
    from lasersteer.control.steering import LaserSteering
    from lasersteer.sim.endoscope import make_scene
    from lasersteer.pipeline import plan_scan

    scene = make_scene(3, n_regions=1, radius_px=(12.0, 14.0), keep_clear_xy=(384, 288), keep_clear_px=40.0)
    plan = plan_scan(scene.render((384, 288)).image, labels=scene.labels, start=(384, 288))
    steer = LaserSteering(plan, dt=0.04, n_actuators=2)
    rng = np.random.default_rng(0)
    image = scene.render((384.0, 288.0), laser="aim", rng=rng).image
    for k in range(30):
        late = 0.09 if k == 25 else 0.0
        steer.step(image, stamp_s=k * 0.04, received_s=k * 0.04 + 0.03 + late)
    assert steer.irregular_periods == 1
    again = LaserSteering(plan, dt=0.04, n_actuators=2)
    for k in range(30):
        again.step(image, stamp_s=k * 0.04, received_s=k * 0.04 + 0.03)
    assert again.irregular_periods == 0


def test_a_procedure_that_skips_every_region_is_not_completed():
    # Over ROS under load every region was skipped as "beyond reach" and the run said completed.
    drive = DriveConfig(columns_px=((40.0, 0.0), (0.0, 40.0)), max_rate=(4.0, 4.0),
                        limits=((-0.3, 0.3), (-0.3, 0.3)))
    cfg = dict(QUICK, n_regions=2, region_radius_px=(10.0, 14.0), max_time_s=200.0)
    m = simulate(SimConfig(drive=drive, jacobian="estimated", **cfg)).metrics
    assert not m["completed"]
    assert "every region was skipped" in (m["stop_reason"] or "")
    assert m["surgical_frames_outside_allowed"] == 0


def _learn_jacobian(kalman: bool, spatial: bool, units: float = 1.0, learn: bool = True, steps: int = 3000):
    """A drive whose Jacobian varies across the view (a bending tool's, a lens's), driven round a
    scan by the estimate itself: the estimate's median relative error over the second half."""
    from lasersteer.control.jacobian import Broyden

    rng = np.random.default_rng(0)
    J0 = np.array([[600.0, 40.0], [-30.0, -650.0]]) / units
    Jx, Jy = 0.25 * J0, -0.15 * np.array([[0.0, 1.0], [1.0, 0.0]]) * J0.max()

    def J(s):
        off = (s - [384.0, 288.0]) / 300.0
        return J0 + off[0] * Jx + off[1] * Jy

    s = np.array([384.0, 288.0])
    est = Broyden(J(s) * 1.05, origin_px=s.copy(), spatial=spatial, kalman=kalman, secant_noise_px=1.0)
    errs = []
    for k in range(steps):
        target = np.array([384 + 200 * np.cos(k / 80), 288 + 150 * np.sin(k / 53)])
        dq = np.linalg.solve(est.at(s), np.clip(target - s, -2, 2))
        ds = J(s + 0.5 * np.clip(target - s, -2, 2)) @ dq + rng.normal(0, 0.1, 2)
        est.observe(dq, ds, learn=learn, at_px=s + 0.5 * ds)
        s = s + ds
        if k > steps // 2:
            errs.append(np.linalg.norm(est.at(s) - J(s)) / np.linalg.norm(J(s)))
    return float(np.median(errs)), est


@pytest.mark.parametrize("kalman", [True, False])
def test_the_online_estimate_learns_a_jacobian_that_varies_across_the_view(kalman):
    # Unlearnt, the estimate is 5 % off at the start and up to ~20 % off across the scan.
    frozen, _ = _learn_jacobian(kalman, spatial=True, learn=False)
    assert frozen > 0.08
    learnt, _ = _learn_jacobian(kalman, spatial=True)
    assert learnt < 0.05
    # One matrix for the whole view cannot follow it as closely.
    assert learnt < _learn_jacobian(kalman, spatial=False)[0]


def test_the_online_estimate_does_not_depend_on_the_actuators_units():
    # The same drive with its actuators in units a thousand times smaller: the same estimate, up to the units.
    a, est_a = _learn_jacobian(True, spatial=True, steps=600)
    b, est_b = _learn_jacobian(True, spatial=True, units=1000.0, steps=600)
    assert a == pytest.approx(b, rel=1e-6)
    np.testing.assert_allclose(est_b.at([300.0, 200.0]) * 1000.0, est_a.at([300.0, 200.0]), rtol=1e-6)


def _given_jacobian_run(camera_latency_frames: int, told=None, frames: int = 600):
    """A 2-actuator drive steered with its (exact) Jacobian given, its camera showing the spot
    ``camera_latency_frames`` late; the steering told that latency (``told``) or not (None)."""
    from lasersteer.control.steering import ControlConfig, LaserSteering
    from lasersteer.pipeline import plan_scan
    from lasersteer.sim.endoscope import make_scene

    scene = make_scene(3, n_regions=1, radius_px=(12.0, 14.0), keep_clear_xy=(384, 288), keep_clear_px=40)
    plan = plan_scan(scene.render((384.0, 288.0), laser="aim").image, labels=scene.labels, start=(384.0, 288.0))
    steer = LaserSteering(plan, dt=0.04, n_actuators=2, jacobian=np.array([[30.0, 0.0], [0.0, 30.0]]),
                          max_rate=[5.0], config=ControlConfig(latency_frames=told))
    q = np.zeros(2)
    history = [q.copy()] * 5
    for k in range(frames):
        shown = history[-1 - camera_latency_frames]
        cmd = steer.step(scene.render(np.array([384.0, 288.0]) + 30.0 * shown, laser="aim").image, stamp_s=k * 0.04)
        q = q + cmd.velocity * 0.04
        history.append(q.copy())
        if cmd.done:
            break
    return steer, k


@pytest.mark.parametrize("latency", [0, 2])
def test_a_given_jacobian_with_an_untold_camera_latency_measures_the_loops_delay(latency):
    # Assuming one frame where there is none, the loop swung the spot 7 px every frame and never
    # reached the path; two where there are three, it reached 12 % of it in 24 s. The image tells.
    steer, frames = _given_jacobian_run(latency)
    assert steer.done and steer.progress == 1.0, steer.report()["events"]
    assert steer.model.delay == latency + 1
    told, told_frames = _given_jacobian_run(latency, told=latency)
    assert frames < 1.7 * told_frames  # the time to find out, and no more
    assert any(e["event"] == "delay" for e in steer.report()["events"])


def test_a_given_jacobian_whose_latency_is_as_assumed_keeps_its_delay():
    steer, frames = _given_jacobian_run(1)
    assert steer.done and not any(e["event"] == "delay" for e in steer.report()["events"])
    assert steer.model.delay == 2


def _correction(gate_sigmas, stall_at: int | None, steps: int = 200):
    """A given Jacobian's image-side correction (``refine_jacobian``) learning a calibration 20
    degrees off from 6 px secants, with the drive stalled from ``stall_at`` on (nothing moves)."""
    from lasersteer.control.jacobian import Broyden

    th = np.radians(-20.0)
    true = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    est = Broyden(np.eye(2), min_px=6.0, spatial=False, kalman=True, prior_rel=0.25, drift_rel=0.02,
                  secant_noise_px=1.0, gate_sigmas=gate_sigmas)
    rng = np.random.default_rng(1)
    for k in range(steps):
        a = k * 0.7
        p = 6.0 * np.array([np.cos(a), np.sin(a)])  # what the given Jacobian says the motion shows
        moved = np.zeros(2) if stall_at is not None and k >= stall_at else true @ p + rng.normal(0, 0.3, 2)
        est.observe(p, moved)
    return np.abs(est.J - true).max(), est


def test_a_given_jacobians_correction_learns_a_calibration_and_refuses_a_stalls_secants():
    err, est = _correction(3.0, None)
    assert err < 0.03 and est.refused == 0
    # A stall for the last 40 secants (before the monitor calls it: its window is a third of a second,
    # at transit speed a secant a frame): refused, the correction stays; learnt, it is run down.
    err, est = _correction(3.0, 160)
    assert err < 0.03 and est.refused >= 35, (err, est.refused)
    broken, _ = _correction(None, 160)
    assert broken > 0.3, broken  # what the test catches: the ungated filter learns the stall


def test_a_calibrations_rotation_seen_along_one_direction_corrects_the_other():
    # A hand-eye rotation of 30 degrees, the spot moved only along x (a first scan's pass): the
    # image-side correction's prior couples its entries as a rotation and a scale do, so it
    # corrects motion along y too, before any is seen.
    from lasersteer.control.jacobian import Broyden, ImageCorrection

    th = np.radians(-30.0)
    true = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    kw = dict(min_px=6.0, prior_rel=0.25, drift_rel=0.02, secant_noise_px=1.0, gate_sigmas=3.0,
              ratio_bounds=(0.5, 2.0))
    rng = np.random.default_rng(3)
    est = ImageCorrection(np.eye(2), **kw)
    rows = Broyden(np.eye(2), spatial=False, kalman=True, **kw)  # each entry on its own
    for k in range(15):
        p = np.array([6.0 * (-1) ** (k // 5), 0.0])
        moved = true @ p + rng.normal(0, 0.3, 2)
        est.observe(p, moved)
        rows.observe(p, moved)
    y = np.array([0.0, 1.0])
    assert np.abs(est.J @ y - true @ y).max() < 0.1, est.J
    assert np.abs(est.J[:, 0] - true[:, 0]).max() < 0.05, est.J
    # What the test catches: entries learnt on their own leave y's column as given.
    assert np.abs(rows.J @ y - true @ y).max() > 0.4, rows.J
    # A scale along one axis (not a rotation or a scale) is still learnt, from both directions.
    est = ImageCorrection(np.eye(2), **kw)
    true = np.diag([1.15, 1.0])
    for k in range(200):
        a = k * 0.7
        p = 6.0 * np.array([np.cos(a), np.sin(a)])
        est.observe(p, true @ p + rng.normal(0, 0.3, 2))
    assert np.abs(est.J - true).max() < 0.03, est.J


def test_a_provisional_correction_is_undone_to_where_it_was_and_kept_once_confirmed():
    # The correction learns at once (a calibration's error raises alarms the correction must
    # answer) but what the last second taught stays provisional: a fault that puts the image in
    # doubt undoes it, for a false spot's motion is objected to up to a second late.
    from lasersteer.control.jacobian import Broyden

    th = np.radians(-20.0)
    true = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])

    def run(est, steps, t0=0.0, rng=np.random.default_rng(2)):
        for k in range(steps):
            a = k * 0.7
            p = 6.0 * np.array([np.cos(a), np.sin(a)])
            est.observe(p, true @ p + rng.normal(0, 0.3, 2), stamp=t0 + 0.04 * k)

    kw = dict(min_px=6.0, spatial=False, kalman=True, prior_rel=0.25, drift_rel=0.02, secant_noise_px=1.0,
              gate_sigmas=3.0, ratio_bounds=(0.5, 2.0))
    est = Broyden(np.eye(2), provisional=True, **kw)
    run(est, 50)
    held = est.pending
    assert np.abs(est.J - true).max() < 0.05 and held == est.secants > 30  # learnt at once, all provisional
    assert np.array_equal(est.confirmed[0], np.eye(2))
    confirmed = est.release(1.0)  # those stamped up to 1.0 s (of 2.0) confirmed
    kept = est.confirmed[0].copy()
    assert 0 < confirmed < held and np.abs(kept - np.eye(2)).max() > 0.2
    assert est.undo() == held - confirmed and est.pending == 0 and est.undone == 1
    assert np.array_equal(est.J, kept)  # back to the confirmed estimate, exactly
    # A secant no calibration explains (the spot still: a stall or a false spot) undoes the
    # provisional ones before it too.
    est = Broyden(np.eye(2), provisional=True, **kw)
    run(est, 20)
    est.release(0.4)
    kept = est.confirmed[0].copy()
    est.observe(10.0 * np.array([1.0, 0.0]), np.zeros(2), stamp=0.8)
    assert est.refused == 1 and est.pending == 0 and np.array_equal(est.J, kept)
    # What the test catches: without ``provisional`` nothing can be undone.
    est = Broyden(np.eye(2), **kw)
    run(est, 50)
    assert est.undo() == 0 and np.abs(est.J - np.eye(2)).max() > 0.2
