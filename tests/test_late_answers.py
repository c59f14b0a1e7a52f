"""An answer that reaches the drive after its period began: the drive ran an earlier command, and
the steering must be told so, or its model of the drive (delay, lag, play) drifts from the drive."""

import numpy as np
import pytest

from lasersteer.control.drive import DriveModel
from lasersteer.ros.steer_node import command_run


def _model():
    return DriveModel(2, 0.04, delay_frames=2, lag_s=0.03, backlash=[0.02, 0.01], stiction=[0.01, 0.0])


def test_a_late_period_is_run_again_with_the_command_the_drive_held():
    rng = np.random.default_rng(0)
    told, truth = _model(), _model()
    held = np.zeros(2)
    for k in range(60):
        v = rng.normal(0, 0.3, 2)
        told.push(v)
        if k % 7 == 3:
            # Late: the drive ran the one before over this period.
            told.replace_last(held)
            truth.push(held)
        else:
            truth.push(v)
        held = v
        np.testing.assert_allclose(told.unseen(), truth.unseen(), atol=1e-12)
        np.testing.assert_allclose(told.last(), truth.last(), atol=1e-12)
    np.testing.assert_allclose(told.command_for(np.array([0.2, -0.1])), truth.command_for(np.array([0.2, -0.1])),
                               atol=1e-12)
    assert told.recent_motion(12).shape == (12, 2)


def test_the_model_says_where_an_unseen_late_answer_would_have_left_the_drive():
    # For each frame the image does not show yet, how much farther the outputs would be had the
    # drive run the command before once more: what a late answer nobody reported leaves behind.
    rng = np.random.default_rng(1)
    model = _model()
    sent = []
    for _ in range(20):
        sent.append(rng.normal(0, 0.3, 2))
        model.push(sent[-1])
    (dev,) = model.unseen_late()  # a delay of 2: one frame unseen
    late = _model()
    for k, v in enumerate(sent):
        late.push(sent[k - 1] if k == len(sent) - 1 else v)  # the last answer late
    np.testing.assert_allclose(dev, late.last() - model.last(), atol=1e-12)
    assert np.hypot(*dev) > 1e-3  # (not a difference of nothing)
    # Told it was late, the model knows what ran: no doubt is left.
    model.replace_last(sent[-2])
    np.testing.assert_allclose(model.unseen_late(), 0.0)
    # And where the output sits in its play, the motor moves without it: the motion that shows
    # whichever side of the play the output really is on.
    model = DriveModel(1, 0.04, delay_frames=1, backlash=[0.2])
    for _ in range(5):
        model.push(np.array([1.0]))
    out, motor = model.preview_both(np.array([-1.0]))
    assert np.allclose(out, 0.0) and np.allclose(motor, -0.04)


def test_the_drive_ran_the_newest_command_out_before_its_period_began():
    v = [np.array([1.0, 0.0]), np.array([2.0, 0.0]), np.array([3.0, 0.0])]
    sent = [(100, v[0]), (140, v[1]), (185, v[2])]
    # On time: nothing to tell.
    assert command_run(sent, 185, 80, 2) is None
    # Late: the one before, if it was out in time.
    np.testing.assert_array_equal(command_run(sent, 180, 80, 2), v[1])
    # Two periods late: the newest out before the period began.
    np.testing.assert_array_equal(command_run(sent, 139, 80, 2), v[0])
    # The held one older than the drive's command timeout: it stopped.
    np.testing.assert_array_equal(command_run(sent, 181, 40, 2), np.zeros(2))
    # Nothing sent before: it stood still.
    np.testing.assert_array_equal(command_run(sent[-1:], 150, 80, 2), np.zeros(2))


@pytest.fixture(scope="module")
def late_runs():
    from lasersteer.control.steering import LaserSteering
    from lasersteer.sim.loop import SimConfig, simulate

    cfg = dict(seed=2, n_regions=2, jacobian="estimated", regions_from="truth", max_time_s=200.0)
    told = simulate(SimConfig(**cfg, late_answers=0.1)).metrics
    original = LaserSteering.drive_ran
    try:
        LaserSteering.drive_ran = lambda self, velocity: None  # a steering that ignores what ran
        ignored = simulate(SimConfig(**cfg, late_answers=0.1)).metrics
    finally:
        LaserSteering.drive_ran = original
    return told, ignored


def test_a_steering_told_of_its_late_answers_completes_where_one_that_is_not_fails(late_runs):
    told, ignored = late_runs
    # One answer in ten reaches the drive a period late (the drive holds the one before).
    assert told["completed"] and told["fault_events"] == 0
    assert told["coverage_planned_pct"] >= 99.0 and told["mean_error_um"] <= 30.0
    assert told["late_answers"] > 0
    # Told, the model knows what ran: the image shows no late answer of its own, and the gate's
    # doubt of the unseen frames (which costs time) stays off; not told, the image shows them.
    assert not told["untold_late_answer_seen"] and ignored["untold_late_answer_seen"]
    # Safety holds either way; the steering that is not told loses its model of the drive.
    assert told["surgical_frames_outside_allowed"] == 0 and ignored["surgical_frames_outside_allowed"] == 0
    assert not ignored["completed"] or ignored["fault_events"] > 0 or ignored["mean_error_um"] > 2 * told["mean_error_um"]
