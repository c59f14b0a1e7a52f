"""LaserSteering: image-based visual servoing of the laser spot along a plan (paper §III), and a better law.

One object per procedure; :meth:`LaserSteering.step` once per camera frame. It
joins the pieces that each live in their own module:

* :mod:`.perception` measures the spot, the tissue's shift, the regions' trackers;
* :mod:`.jacobian` identifies the image Jacobian at start-up (given nothing but each
  actuator's declared velocity limit) and refines it online;
* :mod:`.drive` models the drive's delay, lag, friction and play: it predicts where the spot
  is now from the delayed image, and turns wanted output rates into commands;
* :mod:`.reference` times the reference along the path;
* :mod:`.task` turns image velocities into actuator rates (SVD pseudo-inverse, null-space task);
* :mod:`.monitor` raises faults, :mod:`.supervisor` turns them into pauses, skips and stops;
* :mod:`.gate` decides the laser.

Controllers
-----------
``paper``   The paper's waypoint regulation: q_dot = -lambda J+ (s - s*), at its 100 ms
            iteration, s* advancing to the next waypoint once the error is under 1 px (§IV).
``follow``  Path following with the velocity profile decoupled from the geometry (after Seon,
            Tamadazte & Andreff, T-RO 2015): the reference moves along the path on a speed
            profile; the command is its velocity fed forward plus PI feedback on the error
            between the predicted spot and the reference, e = s - s*, before the reference's
            next step: q_dot = J+ (s*_dot - kp e - ki int e). The reference slows smoothly when
            the spot lags.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from ..errors import MaskError, PlanningError
from ..planning.plan import Plan
from ..regions import rasterise_region, regions_from_labels
from ..vision.detect import DetectorConfig, beam_blind, glint_mask
from ..vision.track import check_frame
from .gate import GateConfig, LaserGate
from .jacobian import Broyden, Identification, IdentificationResult, ImageCorrection
from .monitor import FaultMonitor, MonitorConfig
from .perception import Perception
from .drive import DelayWatch, DriveModel, FrictionEstimator
from .reference import PathReference
from .supervisor import Supervisor
from .task import ServoTask

#: Faults that make the image untrustworthy or the plan stale: the actuators hold still.
PAUSING_FAULTS = frozenset({"no-frame", "stale-frame", "occlusion", "glare", "tissue-moving", "interlock",
                            "operator-pause"})

__all__ = ["ControlConfig", "Command", "LaserSteering", "CONTROLLERS", "DEFAULT_MAX_RATE", "PAUSING_FAULTS"]

CONTROLLERS = ("paper", "follow")

#: The velocity limit assumed for an actuator when none is declared: the simulated Panda's joints
#: and the flexible tool's bending wires (rad/s). Declare your drive's with ``max_rate=``.
DEFAULT_MAX_RATE = 1.0


@dataclass(frozen=True)
class ControlConfig:
    """Controller parameters. Image quantities in px, px/s, px/s^2; gains in 1/s; times in s.

    Nothing here is in an actuator's units except ``backlash`` and ``stiction``, which a user
    gives from a calibration (in their actuators' own units) or leaves to the identification.

    paper_*: the paper's law (gain 1/s, iteration period s, arrival threshold px, waypoint spacing px).
    scan_speed_px_s, transit_speed_px_s: the reference's nominal speeds. The scan speed trades
        path error for time (tune seeds 200-209, estimated Jacobian, the plan's rings smoothed:
        32 px/s 17.3 µm in 54 s, 24 px/s 15.6 µm in 63 s, 22 px/s 15.1 µm in 67 s, 20 px/s
        14.6 µm in 72 s; RESULTS.md, 2026-12-23). The laser's set power is its power at this speed.
    lateral_accel_px_s2: the reference slows in curves to keep speed^2 x curvature under this
        (the spot otherwise cuts tight bends).
    accel_px_s2: the reference reaches and leaves its speeds under this acceleration.
    min_speed_px_s: the reference never crawls slower (one that stops with the laser on burns a spot).
    kp, ki: the follower's feedback gains on e = s - s* (1/s, 1/s^2); ``integral_px_s`` bounds
        the integral term's image velocity; ``gain_delay_ref_s``: the loop delay plus lag these
        gains are for (the Panda's two frames); a slower loop gets proportionally less.
    scan_lag_px, transit_lag_px: the reference runs at full speed while the predicted spot is
        within the first distance of it and stops beyond the second (linearly between).
    stall_release_s: after this long held with no fault, a measured spot on the reference lets it go on.
    drive_headroom: the reference asks at most this share of what the drive can do along the path.
    dwell_s: how long the reference waits on a single shot with the spot on it (whole frames, at
        least one): a shot's dose is the laser's power times this, whatever the camera's frame rate.
    gate_window_px: how far back along the path the gate looks for the measured spot.
    lost_coast_s, lost_advance_s: when the spot is lost, coast on the model this long, the
        reference advancing for the first ``lost_advance_s`` (out of a glint that hid it); the
        stretch coasted over is revisited after recovery, or reported untreated. Still unseen after
        ``lost_coast_s``, it steers back to where the spot was last seen, then searches round
        that point (six points one spot diameter out, six two out; aiming laser only). After a
        knock the interlock reported it never coasts: it holds still until the spot is seen again.
    reidentify_px: with an estimated Jacobian, a spot this far from the path (no fault) means the
        estimate has gone wrong: identify again.
    reach_probe_s: an actuation fault that lasts this long is probed: if the drive moves the spot
        back, the target is beyond its reach (skipped, reported); if not, it is a stall, which lasts
        (counts towards ``actuation_stop_s`` from its onset) until the spot has followed the commands
        for ``reach_probe_s`` + 1 s.
    unfollowed_spots: how far the commands may move the spot, by the model, beyond where it is
        seen to go since it last followed them or was found again after a loss longer than the
        window test's (spot diameters; at least twice what the monitor's window test lets pass,
        and half the path commanded since, as that test allows): beyond, the drive holds still
        and is probed (aiming laser only), the actuation fault stands until the spot is seen to
        follow, and the procedure stops after
        ``MonitorConfig.actuation_stop_s``. A fault alone does not bound it: it lapses within
        ``hold_s`` of the commands stopping, and a spot taken for the laser's that stays still
        (a glint, a highlight) would otherwise be regulated at full gain, driving the tool away
        (``bright-raw`` closed loop, seeds 2001-2002: ~900 px in 8 s before the stop).
    relocate_by_motion: where a probe finds the spot measured still, look for a spot-sized light
        that moved as the probe told the spot to (:func:`lasersteer.vision.detect.find_moved_spot`):
        found, the spot measured was a decoy (a glint, a white blob the whole-frame search took
        for the beam), the tracker follows the light that moved and the procedure goes on; else
        it is a stall, as before. The same where an identification pulse that grows does not move
        the spot measured (the motion not known yet), and, where no spot has been seen at all, a
        start-up search moves the drive a little (aiming laser only) to find it. Off: every such
        probe is a stall, and a spot never seen is waited for.
    confirm_sight: with a given Jacobian, the first spot seen is not steered on until the drive
        has been seen to move it: the drive moves it towards the path at a probe's speed, aiming
        laser only, as far as a search by motion does (17 px for a 5 px spot: ~1 s at 25
        frames/s), and the spot must follow (within the larger of a spot diameter and half the
        motion); else the light that moved so is the spot (``relocate_by_motion``), and failing
        that the next try goes back, then across, four tries at most before the spot seen is
        taken as it is (event ``unconfirmed``). A whole-frame search with no memory of the
        tissue cannot tell a faint beam from a tinted glint or a JPEG camera's chroma speck by
        one frame (looks' seeds 0-19, whole-frame search: 27 of 200 aiming spots under the
        `train` look taken elsewhere, 12 of 200 under `held-out`), and steering on such a
        spot drove it 200 px across the view (`train` 2015). Counted as start-up (phase
        ``identify``); an estimated Jacobian's identification sees the spot follow its pulses
        already. Off: the first spot seen is steered on at once, as before.
    id_target_px: a pulse of the identification must move the spot this far.
    id_pulse_s: each pulse of the identification is held this long (whole frames, at least one),
        so that its motion, and what friction takes from it, does not shrink with a faster camera.
    broyden_gain, broyden_min_px: the online Jacobian update: secants over the frames it takes
        the spot to move ``broyden_min_px`` (either update), each correcting J by ``broyden_gain``
        of its error (``jacobian_update = 'broyden'`` only).
    spatial_jacobian: the estimated Jacobian varies linearly across the view (a bending tool's and
        a lens's do), learnt online; False: one matrix.
    jacobian_update: how each secant corrects the estimate: 'kalman' (a Kalman filter on the
        Jacobian's entries, whose uncertainty and drift are relative to each actuator's identified
        column, so it weighs a secant by what it already knows) or 'broyden' (a fixed share,
        ``broyden_gain``, of the secant's error along the motion).
    kalman_prior_rel, kalman_spatial_rel: the Kalman update's prior uncertainty of each
        identified column (share of its norm) and of its variation across 100 px of view.
    kalman_drift_rel: how much a column may change (share of its norm) per 100 px the spot
        travels: the Jacobian of a bending tool or an arm moves as the robot does.
    kalman_noise_px: the error of one secant's measured motion, px (the spot fit at both ends
        plus the play and friction the model leaves).
    refine_jacobian: with a given Jacobian (follow controller), learn online how the spot's
        motion differs from what it says, as a 2x2 image-side correction C (the Jacobian used is
        C times the one given): a hand-eye calibration's rotation, a wrong scale (mm per px, a
        lens). By a Kalman update on C's entries (:class:`.jacobian.ImageCorrection`), over the
        same secants as an estimated Jacobian's, each refused where its error is more than 3 of
        its predicted standard deviations (a stall in a secant's middle) or its motion less than
        half or more than twice the one predicted (a still spot taken for the laser's, a slip:
        the monitor's to judge); C is held within 0.5-2x
        and applied once it is significant (more than 3 % from the identity and 3 of its own
        standard deviations), so that a calibration that is right is used as it is. Used as
        given, on the Panda + tool one 15 degrees off raised the mean path error from 11 to 64 µm
        and one 30 degrees off to 97 µm with 17 fault events in 4 runs (RESULTS.md, closed loop,
        2026-12-25 (day)). Event ``jacobian-corrected`` when the correction passes 5 degrees or
        10 % (check the calibration); the report's ``jacobian_correction``. On by default; off,
        a given Jacobian is used as given (as ViSP uses a given interaction matrix).
    refine_defer_s: what the correction learnt stays provisional this long (s): a fault that puts
        the image in doubt (the spot lost or hidden, glare, the tissue moving, a frame missing)
        or a secant refused returns it to where it was before. The monitor takes up to a second
        to object to a false spot, and what one showed in that second taught an exact
        Jacobian a 20 % correction when kept at once (fault matrix, `spot-gone` seed 2). An
        actuation fault undoes nothing: a calibration's error raises it, and the correction is
        what answers it. 0: kept at once.
    refine_prior_rel: the correction's prior uncertainty as a rotation and a scale, per entry
        (a calibration within a quarter, in rotation or scale): the entries are coupled as those
        couple them, so that the motion seen in one direction corrects the other too.
    refine_general_rel: its prior uncertainty otherwise (a shear, a scale along one axis), per entry.
    refine_drift_rel: how much the correction may change per 100 px the spot travels (a
        calibration's error is nearly constant; a model Jacobian wrong differently across the
        view needs more).
    backlash, stiction: each actuator's play (full width) and friction (rate lost), when known
        from a calibration, in the actuators' own units; None: none known (with an estimated
        Jacobian the identification measures the play).
    backlash_share: how much of a calibrated play the compensation takes up.
    identified_backlash_share: how much of the play the identification measured it takes up: an
        overestimated play, over-compensated, makes every correction reverse the next (a limit
        cycle), so a measured one is trusted less than a calibrated one (tuned on family seeds 0-39).
    adapt_friction: with an estimated Jacobian and no calibrated friction, refine the friction the
        identification measured from the motion seen while steering.
    latency_frames: the camera's latency in frames when known. None: measured. With an
        estimated Jacobian the identification measures the loop's delay; with a given one the
        steering starts from 1 frame and checks it against the image (:class:`.drive.DelayWatch`:
        which delay explains the spot's motion over the last 2 s; event ``delay`` when it
        changes), since one frame too many makes the loop swing the spot every frame.
    lag_s: the drive's first-order lag when known (a given Jacobian assumes 0 when None).
    max_delay_s: the longest loop delay (camera latency plus the drive's, seconds) the
        identification and the delay watch try. A loop slower than this is read as this slow and
        fails (a camera of 6 frames' latency at 25 frames/s against 0.24 s, the default before
        2026-12-22: every run stopped at the time limit with 0-16 % treated). Raising it costs the
        first actuator's identification pulses a longer wait.
    track_every_frames, shift_every_frames: tracking schedule (a CSRT update costs 14-25 ms).
    recheck_every_s: look for residues again every this many seconds (a full detection, in the
        worker process with ``background_detection``; 0: only while a region's tracker is lost);
        a residue that no planned region covers is reported (event 'unplanned',
        :attr:`LaserSteering.unplanned`), never treated: the plan is the surgeon's.
    period_tolerance: a frame stamped more than this share of a period late on the last one (a
        frame the controller missed) teaches nothing: no identification pulse, no Jacobian update,
        no actuation check is measured over it. With the controller's own clock
        (``step(received_s=)``) a step more than half a period late on the last does the same.
        On such a frame the surgical laser waits (the reference with it): the prediction is unsure.
    missed_period_drive: what the drive does in a period the controller missed (the stamps show
        it): 'hold' runs the last command on (a ros2_control forward command controller), 'zero'
        stops (a drive with a command timeout shorter than a period). The latency predictor
        runs the same, so that it knows where the spot went meanwhile.
    dose_control: the surgical laser's power follows the spot's speed (``Command.laser_power``,
        the share of the laser's set power): the dose per unit of path stays what it is at the
        nominal scan speed where the reference slows in curves, waits or the spot lags, times the
        plan's power profile where the plan has one (its dose plan, ``Segment.power``; the
        follower only; a single shot's dwell is planned at full power). False: full power always
        (a laser that only switches on and off).
    directional_inset: (the follower) the gate's prediction inset (``GateConfig.prediction_sigmas``) towards an
        edge uses the prediction error along that edge's normal (a drive that moves in stick-slip
        steps along the path errs along the edge, not across it); False: its magnitude, whatever
        its direction.
    prediction_min_samples: (the follower) the gate's prediction error is measured (each prediction against the
        image that later shows its moment) once this many have been checked; before, it is one
        frame's error times the frames predicted across.
    prediction_tail: (the follower) the predicted points, moved by any of the prediction errors of the
        monitor's last ``prediction_tail_s`` that its robust scale left out (slips), must stay allowed
        (family member 4221: a stick-slip drive slipped 1.8 px past a 2-scale inset); False: the
        scale alone.
    max_blind_share: a region on more than this share of which every pixel the spot would cover has
        the aiming beam's channel within ``min_headroom`` of clipping, in the frame the reference
        sets off for it (the camera saturates there: the spot cannot be seen on it, and every pass
        over it would be coasted blind, the surgical laser off), is treated on the part of it the
        spot can be seen on whole, and the rest reported untreated, the camera's exposure named as
        the cause; where no part is left, it is left out of the path. 1: never (the spot is then
        lost on it, searched for and, where it stays unseen, the procedure stops).
    min_headroom: how far below clipping (a share of the full scale) the beam's channel must lie
        for the aiming spot to count as seen there (default: clipping itself). A spot needs more
        to be found: on the looks' development seeds (`train-raw`, `bright-raw` 0-19, ad-hoc
        `out/s43/vis.py`) an aiming spot where 10 grey levels (of 255) or more were left was found
        in 99 % of 853 tries with the tissue remembered, where fewer were in 20 % of 347; but the
        loop treats much of such a residue from the seeable pixels round each pass (0.04 left
        `bright-raw` 2011's first residue 17 % treated, against 97 % with clipping).
    region_lost_s: (the follower) where the spot has been lost for this long in all while the
        reference was in one region, the rest of that region is left out of the path (one transit on
        to the next) and reported: a residue the camera cannot show the spot on (near saturation)
        that the sight check let through. On the renderer's own Panda bench the spot is lost 1.6 s
        at most in a whole run, and the fault matrix's blood hides it for 3 s; 0: never.
    late_answer_bound: (the follower) the spot must stay allowed also where it ends if this frame's
        command reaches the drive after its period began and the drive runs the one before once
        more (a transport that does not say so: the steering learns of a late answer only when it
        is told, after the fact), and, once the image has shown a frame the drive ran late that
        it was not told of (report: ``untold_late_answer_seen``), where it is now if one of the
        frames the image does not show yet was such a one; False: only where this frame's command
        takes it.
    faint_far_is_no_spot: a spot measured fainter than the gate trusts (``GateConfig.min_spot_z``)
        and farther from where the commands put it than a jump allows is no spot (the spot search
        reports none, the tracker's memory stays as it was): more likely the frame's noise than a
        knock, which a strong spot still shows.
    play_either_side: (the follower) the spot must stay allowed also where this frame's command
        takes it if each output's play is on the other side from the model's belief (the motion
        the model sends into the play moves the output, or the reverse): no image shows that side
        while an output sits in its play, and an answer the drive ran otherwise leaves it wrong.
    """

    controller: str = "follow"
    paper_gain: float = 6.0
    paper_period_s: float = 0.1
    paper_arrival_px: float = 1.0
    paper_waypoint_px: float = 2.5
    scan_speed_px_s: float = 22.0
    transit_speed_px_s: float = 150.0
    lateral_accel_px_s2: float = 150.0
    accel_px_s2: float = 500.0
    min_speed_px_s: float = 4.0
    kp: float = 20.0
    ki: float = 15.0
    integral_px_s: float = 30.0
    gain_delay_ref_s: float = 0.08
    scan_lag_px: tuple[float, float] = (0.35, 1.0)
    transit_lag_px: tuple[float, float] = (1.5, 5.0)
    stall_release_s: float = 1.0
    drive_headroom: float = 0.6
    dwell_s: float = 0.08
    gate_window_px: float = 6.0
    lost_coast_s: float = 3.0
    lost_advance_s: float = 1.6
    reidentify_px: float = 25.0
    reach_probe_s: float = 1.0
    unfollowed_spots: float = 4.0
    relocate_by_motion: bool = True
    confirm_sight: bool = True
    id_target_px: float = 4.0
    id_pulse_s: float = 0.04
    broyden_gain: float = 0.3
    broyden_min_px: float = 6.0
    spatial_jacobian: bool = True
    jacobian_update: str = "kalman"
    kalman_prior_rel: float = 0.1
    kalman_spatial_rel: float = 0.2
    kalman_drift_rel: float = 0.1
    kalman_noise_px: float = 1.0
    refine_jacobian: bool = True
    refine_prior_rel: float = 0.25
    refine_general_rel: float = 0.1
    refine_drift_rel: float = 0.02
    refine_defer_s: float = 1.5
    backlash: tuple[float, ...] | None = None
    stiction: tuple[float, ...] | None = None
    backlash_share: float = 1.0
    identified_backlash_share: float = 1.0
    adapt_friction: bool = False
    latency_frames: int | None = None
    lag_s: float | None = None
    max_delay_s: float = 0.48
    track_every_frames: int = 100
    shift_every_frames: int = 2
    recheck_every_s: float = 0.0
    period_tolerance: float = 0.25
    missed_period_drive: str = "hold"
    dose_control: bool = True
    directional_inset: bool = True
    prediction_min_samples: int = 25
    prediction_tail: bool = True
    late_answer_bound: bool = True
    play_either_side: bool = True
    faint_far_is_no_spot: bool = True
    max_blind_share: float = 0.5
    min_headroom: float = 0.015
    region_lost_s: float = 8.0


@dataclass(frozen=True)
class Command:
    """What to do this frame.

    velocity: actuator rates (n_actuators,), each in its units per second; laser: 'off' | 'aim' |
    'surgical'; done: the path is complete, or the procedure stopped; phase: see
    :data:`lasersteer.control.supervisor.PHASES`; desired_px / measured_px: reference and measured
    spot (x, y) or None; region: id or None; faults: the monitor's active faults this frame;
    t_s: the procedure time this command answers; laser_power: the surgical laser's power this
    frame as a share of its set power, 0-1 (0 unless ``laser`` is 'surgical'; see
    ``ControlConfig.dose_control``). A laser that only switches reads ``laser`` alone.
    """

    velocity: np.ndarray
    laser: str
    done: bool
    phase: str
    desired_px: tuple[float, float] | None
    measured_px: tuple[float, float] | None
    region: int | None
    faults: tuple[str, ...] = ()
    t_s: float = 0.0
    laser_power: float = 0.0


class LaserSteering:
    """Steer the laser spot along ``plan`` from camera frames.

    Args:
        plan: the scan plan (image pixels).
        dt: frame period, seconds.
        n_actuators: number of actuators the velocities are for.
        jacobian: (2, n) image Jacobian (px per actuator unit), a callable returning the current
            one (a calibrated robot), or None to estimate it (start-up identification, then Broyden).
        controller: 'follow' (default) or 'paper'.
        weights: cost of each actuator's motion in the weighted pseudo-inverse (default 1).
        max_rate: each actuator's velocity limit, in its own units per second (a scalar for all):
            the one thing a user always knows of a drive. Commands never exceed it; the
            identification sizes its steps from it; the reference never asks for more than the
            drive can do. Default :data:`DEFAULT_MAX_RATE` (the simulated Panda + tool's).
        config, gate, detector, monitor: parameters.
        tracking: track the tissue and the regions (:class:`lasersteer.vision.Tracker`): the plan
            follows the tissue when it moves, and a region whose tracker is lost is not lased.
            The first frame given to :meth:`step` is the plan's reference.
        background_detection: run the re-detections of lost regions in a worker process of lower
            priority and the region trackers' CSRT calls (10-25 ms each) in a worker thread, so
            that no frame waits for one (a live camera); off, a run repeats exactly (a simulation).

    Call :meth:`step` once per frame; apply ``Command.velocity`` until the next frame.
    Faults (see :mod:`lasersteer.control.monitor`) pause the procedure: the reference
    waits, the surgical laser is off, and frames that cannot be trusted hold the
    actuators still. It resumes when the fault clears, or stops (``Command.phase``
    'stopped', :meth:`report` says why) when it does not clear in time.
    """

    def __init__(self, plan: Plan, dt: float = 0.04, n_actuators: int = 2,
                 jacobian: np.ndarray | Callable[[], np.ndarray] | None = None, controller: str | None = None,
                 weights=None, config: ControlConfig = ControlConfig(), gate: GateConfig = GateConfig(),
                 detector: DetectorConfig = DetectorConfig(), monitor: MonitorConfig = MonitorConfig(),
                 tracking: bool = True, max_rate=None, background_detection: bool = False):
        controller = controller or config.controller
        if config.jacobian_update not in ("kalman", "broyden"):
            raise PlanningError(f"jacobian_update must be 'kalman' or 'broyden', got {config.jacobian_update!r}")
        if config.missed_period_drive not in ("hold", "zero"):
            raise PlanningError(f"missed_period_drive must be 'hold' or 'zero', got {config.missed_period_drive!r}")
        if controller not in CONTROLLERS:
            raise PlanningError(f"unknown controller {controller!r}; choose one of: {', '.join(CONTROLLERS)}")
        if not (np.isfinite(dt) and dt > 0):
            raise PlanningError(f"dt must be a positive frame period in seconds, got {dt}")
        n = int(n_actuators)
        if n < 1:
            raise PlanningError(f"n_actuators must be at least 1, got {n_actuators}")
        rate = np.broadcast_to(np.asarray(DEFAULT_MAX_RATE if max_rate is None else max_rate, float), (n,)).copy()
        if not np.all(np.isfinite(rate) & (rate > 0)):
            raise PlanningError(f"max_rate must be positive velocity limits (one per actuator), got {max_rate}")
        w = np.ones(n) if weights is None else np.broadcast_to(np.asarray(weights, float), (n,)).copy()
        if not np.all(np.isfinite(w) & (w > 0)):
            raise PlanningError(f"weights must be positive costs (one per actuator), got {weights}")
        self.plan = plan
        self.dt = float(dt)
        self.n = n
        self.max_rate = rate
        self.weights = w
        self.controller = controller
        self.config = config
        self.detector = detector
        self.gate = LaserGate(plan.regions, plan.spot_diameter_px, gate, plan.no_fire, dt_s=self.dt)
        self.monitor = FaultMonitor(monitor, self.dt)
        self.sup = Supervisor()
        self.perception = Perception(plan.regions, plan.spot_diameter_px, detector, tracking,
                                     config.track_every_frames, config.shift_every_frames, background_detection)
        self.task = ServoTask(config.kp if controller == "follow" else config.paper_gain, w, rate)
        self.path = PathReference(plan)
        self._plan0 = plan
        self._plan_shift = np.zeros(2)
        #: Residues a recheck found that no planned region covers (``ControlConfig.recheck_every_s``).
        self.unplanned: list[dict] = []
        self._rechecked = None
        self._recheck_every = int(round(config.recheck_every_s / self.dt)) if config.recheck_every_s > 0 else 0
        self._drift_checked = np.zeros(2)
        self._jac_source = jacobian
        self.estimating = jacobian is None
        self._J: np.ndarray | None = None if jacobian is None or callable(jacobian) else \
            self._check_jacobian(np.asarray(jacobian, float))
        self._id = Identification(n, self.dt, rate, config.id_target_px, pulse_s=config.id_pulse_s,
                                  max_delay_s=config.max_delay_s) if self.estimating else None
        self.identification: IdentificationResult | None = None
        self._broyden: Broyden | None = None
        #: A given Jacobian's image-side correction, learnt online (``refine_jacobian``).
        self._correction: ImageCorrection | None = None
        if jacobian is not None and config.refine_jacobian and controller == "follow":
            self._correction = ImageCorrection(
                np.eye(2), min_px=config.broyden_min_px, prior_rel=config.refine_prior_rel,
                general_rel=config.refine_general_rel, drift_rel=config.refine_drift_rel,
                secant_noise_px=config.kalman_noise_px, gate_sigmas=3.0, ratio_bounds=self._CORRECTION_RANGE,
                provisional=config.refine_defer_s > 0)
        self._corrected_told = False
        self._correcting = False  # the correction is significant, and applied
        self._undone_seen = 0
        self._friction: FrictionEstimator | None = None
        delay = 1 + (1 if config.latency_frames is None else int(config.latency_frames))
        self.model = DriveModel(n, self.dt, delay, config.lag_s or 0.0, self._per_actuator(config.backlash, "backlash"),
                                self._per_actuator(config.stiction, "stiction"), config.backlash_share,
                                max_delay_s=config.max_delay_s)
        # A given Jacobian with no latency told: the delay the model assumes is checked against
        # the image (the identification measures it when the Jacobian is estimated).
        self._delay_watch = DelayWatch(self.dt, max_delay_s=config.max_delay_s) if (
            jacobian is not None and config.latency_frames is None and controller == "follow") else None
        self._profiled = False
        self._cap_J: np.ndarray | None = None
        self._t = 0.0
        self._frames = 0
        self._integral = np.zeros(2)
        self._ki = config.ki
        self._last_meas: np.ndarray | None = None
        self._hold = np.zeros(n)
        self._next_control = 0.0
        self._waypoints = self._make_waypoints() if controller == "paper" else None
        self._wp = 0
        self._wp_best: tuple = (None, np.inf, 0.0)  # (waypoint, closest distance px, when) for the paper law
        self._dwell = 0
        self._freeze = False
        self._lost_from: float | None = None
        self._dead_reckoned: np.ndarray | None = None
        self._revisited: list[tuple[float, float]] = []
        self._sight_checked: set[int] = set()  # regions whose pixels were checked for the beam's sight
        self._lost_in: dict[int, float] = {}  # seconds the spot was lost with the reference in each region
        self._left: set[int] = set()  # regions whose rest was left for it
        self._lased: set[int] = set()  # regions the surgical laser has been on in
        self._probe: dict | None = None
        #: The frame the identification's last pulse began on, and the tissue's shift then.
        self._id_frame: tuple[np.ndarray, tuple | None] | None = None
        #: The start-up search for a spot never seen (:meth:`_search_unseen`): its try under way.
        self._search: dict | None = None
        #: Whether the drive has been seen to move the spot steered on (:meth:`_confirm_sight`),
        #: and the confirmation's try under way.
        self._sighted = False
        self._sight: dict | None = None
        #: When the actuation fault a probe found to be a stall began (s), until the spot follows again.
        self._stall_since: float | None = None
        #: Frames left whose motion the monitor's account cannot know (a missed period shows late).
        self._unaccounted = 0
        #: The monitor's account (its epoch) that passed its bound: should it fall back near zero,
        #: the spot is seen where the commands put it after all, and what stood still was the measurement.
        self._unfollowed_epoch: int | None = None
        #: The last reach probe: (its direction, when it ended (s), whether it found a stall).
        self._last_probe: tuple[np.ndarray, float, bool] | None = None
        self._refused = False
        self._knocked = False  # the interlock saw a knock and the spot has not been seen since
        self._here: np.ndarray | None = None
        self._dry_from: float | None = None
        self._dry_reason = ""
        self._sigma_seen = 0.0
        self._last_push = np.zeros(2)
        from collections import deque

        self._ages: deque[float] = deque(maxlen=250)
        self._last_stamp: float | None = None
        self._last_received: float | None = None
        self._sent = np.zeros(n)
        self._power = 1.0  # the surgical laser's power share decided this frame (dose control)
        self._search_k = 0  # which search point a spot lost after its coast is steered to
        self._predictions: deque = deque(maxlen=16)  # (frame the image will show it, predicted xy)
        self.irregular_periods = 0
        self.late_answers = 0  # periods the drive ran an earlier command: this one reached it late
        self._untold_late = False  # the image showed a frame run late, untold (:meth:`_watch_untold_late`)
        self._calm = 0  # frames since the last with a fault, a probe or a doubtful measurement
        self._late = False
        self._predicted_on = -1  # the step whose period the newest gate prediction is of
        #: Frames a scan asked for the surgical laser and the gate refused it, by the gate's reason.
        self.gate_refusals: dict[str, int] = {}
        self._last_partial = False
        self._operator_pause = False
        self._aborted: str | None = None
        self._offs: deque[float] = deque(maxlen=max(2, int(round(1.0 / self.dt))))
        self.done = False
        self._schedule_gains()

    # -- public ----------------------------------------------------------------------------
    @property
    def jacobian(self) -> np.ndarray | None:
        """The image Jacobian in use (estimated or given), (2, n) px per actuator unit."""
        if self._broyden is not None:
            return self._broyden.at(self._here)
        J = self._given_jacobian()
        if J is None or not self._correcting:
            return J
        return self._check_jacobian(self._corrected(self._correction.J) @ J)

    #: The least correction applied (spectral norm of C - I): a few per cent is within what the
    #: feedback absorbs, and a correction learnt from noise near the identity would only perturb a
    #: calibration that is right.
    _CORRECTION_MIN = 0.03

    def _check_correction(self) -> None:
        """Apply the correction once it is significant (beyond :attr:`_CORRECTION_MIN`, and three
        of its own standard deviations from the identity over its four entries), and from then on."""
        c = self._correction
        if self._correcting or c is None or c._P is None:
            return
        # Its distance from the identity in its own uncertainty (Mahalanobis): known along the
        # motion seen, before the other direction is.
        self._correcting = (float(np.linalg.norm(c.J - np.eye(2), 2)) > self._CORRECTION_MIN
                            and c.distance(c.J) > 9.0)

    #: How far a given Jacobian's correction may scale it, either way (a calibration off by more
    #: is not one; a still spot taken for the laser's would run the correction down).
    _CORRECTION_RANGE = (0.5, 2.0)

    @classmethod
    def _corrected(cls, C: np.ndarray) -> np.ndarray:
        """The correction ``C`` with its singular values held within :attr:`_CORRECTION_RANGE`."""
        U, sv, Vt = np.linalg.svd(C)
        return U @ np.diag(np.clip(sv, *cls._CORRECTION_RANGE)) @ Vt

    def _given_jacobian(self) -> np.ndarray | None:
        """The Jacobian the user gave, at the drive's pose now (None: estimated)."""
        if callable(self._jac_source):
            return self._check_jacobian(np.asarray(self._jac_source(), float))
        return self._J

    @property
    def jacobian_correction(self) -> np.ndarray | None:
        """The 2x2 image-side correction in use for a given Jacobian (``refine_jacobian``; the
        Jacobian used is it times the one given): the identity until the one learnt is
        significant; None with an estimated Jacobian or the refinement off."""
        if self._correction is None:
            return None
        return self._corrected(self._correction.J) if self._correcting else np.eye(2)

    @property
    def stop_reason(self) -> str | None:
        return self.sup.stop_reason

    @property
    def plan_followed(self) -> Plan:
        """The plan as followed, in the first frame's coordinates: the plan given, with its opening
        transit re-routed from where the start-up identification left the spot (score against it)."""
        return self._plan0

    @property
    def tracker(self):
        """The region and tissue tracker (None before the first frame, or when tracking is off)."""
        return self.perception.tracker

    @property
    def progress(self) -> float:
        """Share of the path done, 0-1."""
        if self.controller == "follow":
            return float(min(1.0, self.path.sigma / max(self.path.length, 1e-9)))
        return float(min(1.0, self._wp / max(len(self._waypoints) - 1, 1)))

    def current_region(self) -> int | None:
        """The id of the region the reference is in now (None on an inter-region transit)."""
        r = int(self.path.region[self._ref_index()])
        return r if r > 0 else None

    def next_region(self) -> int | None:
        """The id of the next region the path treats from here (None when none is left)."""
        ahead = self.path.region[self._ref_index():]
        ahead = ahead[ahead > 0]
        return int(ahead[0]) if len(ahead) else None

    def report(self) -> dict:
        """What happened: completed or why stopped, progress, untreated regions and stretches, events,
        and what the identification measured."""
        s_now = float(self.path.s[self._ref_index()])
        if self._lost_from is not None:
            s_now = min(s_now, self._lost_from)  # what was coasted over blind is not treated
        untreated = set(self.sup.skipped)
        if self.sup.stop_reason:
            for rid in {int(r) for r in self.path.region[self.path.s > s_now + 1e-6] if r > 0}:
                if self.path.scan[(self.path.region == rid)].any():
                    untreated.add(rid)
        ident = self.identification
        return {"completed": bool(self.done and self.sup.stop_reason is None), "stop_reason": self.sup.stop_reason,
                "progress": self.progress, "untreated_regions": sorted(untreated),
                "skipped_regions": {str(k): v for k, v in sorted(self.sup.skipped.items())},
                "partly_treated_regions": {str(k): v for k, v in sorted(self.sup.parts.items())},
                "untreated_stretches": list(self.sup.untreated_stretches), "events": list(self.sup.events),
                "unplanned_residues": [dict(u) for u in self.unplanned],
                "identified_backlash": None if ident is None else [float(b) for b in ident.backlash],
                "identified_stiction": None if ident is None else [float(f) for f in ident.stiction],
                "identified_delay_frames": None if ident is None else ident.delay_frames,
                "identified_lag_s": None if ident is None else ident.lag_s,
                "identification_s": None if ident is None else ident.duration_s,
                "identification_rejected_pulses": None if ident is None else ident.rejected_pulses,
                "jacobian_correction": None if self.jacobian_correction is None else
                self.jacobian_correction.round(4).tolist(),
                "irregular_periods": int(self.irregular_periods),
                "late_answers": int(self.late_answers),
                "faint_spots_rejected": self.perception.faint_spots_rejected,
                "untold_late_answer_seen": self._untold_late,
                "gate_refusals": dict(sorted(self.gate_refusals.items()))}

    def drive_ran(self, velocity) -> None:
        """Tell the steering that the drive ran ``velocity`` (each actuator's own units per second)
        over the last step's period, not that step's command: the answer reached the drive after
        its period began (a late answer on a loaded machine), so the drive held an earlier command
        (or stopped, past its command timeout).

        Call it right after the step whose command was late, before the next step. The drive model
        runs that period again with what ran, so the latency predictor, the play and the gate's
        prediction stay true; the next step teaches nothing (no identification pulse, Jacobian or
        friction update from it). The ROS steering node finds late answers from the time the frame
        was sent (its message's source time) and its own publication time.
        """
        v = np.asarray(velocity, float).reshape(-1)
        if v.shape != (self.n,) or not np.all(np.isfinite(v)):
            raise PlanningError(f"drive_ran needs one finite velocity per actuator ({self.n}), got {velocity}")
        before = self.model.last()
        moved = self.model.replace_last(v)
        J = self.jacobian
        if J is not None and self._predictions and self._predicted_on == self._frames:
            # The gate's newest prediction assumed the command sent: move it by what ran instead.
            frame, xy = self._predictions[-1]
            self._predictions[-1] = (frame, xy + J @ (moved - before))
        self._late = True
        self.late_answers += 1

    def pause(self) -> None:
        """Hold still with the aiming laser only, until :meth:`resume` (an operator's pause never
        turns into a stop, however long)."""
        if not self._operator_pause:
            self._operator_pause = True
            self.sup.event("operator", "paused")

    def resume(self) -> None:
        """Go on after :meth:`pause`."""
        if self._operator_pause:
            self._operator_pause = False
            self.sup.event("operator", "resumed")

    def abort(self, reason: str = "aborted by the operator") -> None:
        """Stop the procedure: the next step answers zero velocity and the laser off."""
        self._aborted = reason

    @property
    def paused_by_operator(self) -> bool:
        return self._operator_pause

    # -- the step --------------------------------------------------------------------------
    def step(self, frame: np.ndarray | None, secondary: np.ndarray | None = None,
             stamp_s: float | None = None, interlock: bool = False, received_s: float | None = None) -> Command:
        """Measure the spot in ``frame`` and return this frame's command.

        ``frame`` None: no image arrived this period. ``stamp_s``: the frame's capture time on
        this controller's clock (``step`` k runs at k * dt), if the camera stamps frames; a frame
        older than the camera's usual latency is then not trusted. ``interlock`` True: a hardware
        interlock faster than the camera (wire tension, joint torque) says the spot was knocked:
        the surgical laser is off at once and the procedure pauses until it clears.
        ``received_s``: when the frame reached the controller, on its own clock (seconds, any
        epoch: only its changes count), for a drive that runs on real time: more than a period
        since the last frame (frames missed) means the drive ran the last command that much
        longer; that period teaches nothing and the drive model runs the held command on.
        Without it, gaps in ``stamp_s`` stand for it. An answer that reached the drive too late
        for its period is told afterwards, with :meth:`drive_ran`.
        """
        mon, cfg = self.monitor, self.config
        self.sup.t_s = self._t
        mon.tick()
        self._frames += 1
        if interlock:
            mon.raise_fault("interlock")
            self._knocked = True
        if self._operator_pause:
            mon.raise_fault("operator-pause", 0)
        if self._aborted and not self.done:
            self.sup.stop(self._aborted)
            self.done = True
        seen = None
        irregular = self._missed_periods(stamp_s, received_s) or self._late
        self._late = False
        if frame is None:
            mon.raise_fault("no-frame", 0)
        else:
            check_frame(frame)
            if stamp_s is not None and self._stale(self._t - float(stamp_s)):
                mon.raise_fault("stale-frame", 0)
            mon.image(frame)
            if not (mon.active() & {"stale-frame", "occlusion", "glare"}):
                seen = self.perception.measure(frame, self.current_region(), self._spot_expected())
                self._tissue(frame, seen.shift)
            self._recheck()
        meas = None if seen is None else seen.spot
        if self.estimating and not self._id.finished:
            if meas is not None:
                self._here = meas
            v = self._id.step(meas if not mon.active() else None, irregular=irregular)
            if self._here is None and not self._id.failed and frame is not None and not mon.active() - {"spot-lost"}:
                # Never seen yet: nothing for the identification to measure. Move the drive a
                # little, aiming laser only, and look for the light that moves.
                found = self._search_unseen(None, frame)
                if found is not None:
                    return found
            if self._id.unmoved:
                self._id.unmoved = False
                found = self._relocate_identifying(frame, meas)
                if found is not None:
                    return found
            if self._id.pulse_began and frame is not None:
                self._id_frame = (frame.copy(), self.perception.shift_px)
            if self._id.failed:
                self.sup.stop(self._id.failed)
                self.done = True
                return self._emit(np.zeros(self.n), "stopped", meas, None, None, "off")
            if self._id.finished:
                self._identified(self._id.result)
            return self._emit(v, "identify", meas, None, None, "aim")
        if not self._profiled:
            self._set_profile()
        if self.done:
            return self._emit(np.zeros(self.n), "stopped" if self.sup.stop_reason else "done", meas, None,
                              None, "off")
        if meas is not None:
            self._here = meas
        J = self.jacobian
        self.task.set_interaction(J)
        self._update_cap(J)
        pause = mon.active() & PAUSING_FAULTS
        if pause:
            # The image cannot be trusted (or the tissue moves under the plan): hold still, aim only.
            self._integral[:] = 0
            self._last_meas = None
            mon.motion(None, None)
            shown = self.model.motion_shown()
            self._account_motion(None if shown is None else J @ shown, meas, irregular)
            held = self.sup.timer("paused", not self._operator_pause, self.dt)
            if held > mon.config.pause_stop_s:
                self.sup.stop(f"paused for {held:.1f} s ({', '.join(sorted(pause))})")
                self.done = True
                return self._emit(np.zeros(self.n), "stopped", meas, None, None, "off")
            return self._emit(np.zeros(self.n), "paused", meas, None, None, "aim")
        if self._sight is not None or (meas is not None and not self._sighted):
            out = self._confirm_sight(J, meas, frame)
            if out is not None:
                return out
        self.sup.timer("paused", False, self.dt)
        shown = self.model.motion_shown()
        inc = None if shown is None else J @ shown
        moved = None if meas is None or self._last_meas is None else meas - self._last_meas
        # Over a period of another length the commands moved the spot by another amount than
        # shown: neither the actuation check nor the estimate measures across it.
        # A spot partly behind a glint is steered by, but its centroid is pixels off: its motion
        # is no evidence of a fault, of the Jacobian or of the gate's prediction error.
        partial = seen is not None and seen.partial
        doubtful = partial or self._last_partial
        self._last_partial = partial
        self._account_motion(inc, None if partial else meas, irregular)
        # Only a calm loop is judged (no fault, no probe, for a second): a spot relocated, knocked
        # or taken off a blob moves in ways no command explains (`held-out` 2024: a "late answer"
        # seen 0.1 s after an actuation fault cleared).
        self._calm = 0 if (irregular or doubtful or mon.active() or self._probe is not None) else self._calm + 1
        if self._calm * self.dt >= 1.0:
            self._watch_untold_late(moved, inc, J)
        mon.motion(None if partial else meas, inc if not irregular else None)
        self._check_predictions(None if partial else meas, irregular)
        if self._delay_watch is not None:
            # Jumps count: a wrong delay makes the spot jump every frame (a knock's is capped).
            recent = self.model.recent_motion(self._delay_watch.max_delay)
            self._delay_watch.measured(moved if not (irregular or doubtful) else None,
                                       None if recent is None else recent @ J.T)
            better = self._delay_watch.check(self.model.delay)
            if better is not None:
                self.sup.event("delay", f"the image shows each command {better} frame(s) after it is sent, "
                                        f"not {self.model.delay}: the latency predictor now uses {better}")
                self.model.configure(delay_frames=better)
                self._schedule_gains()
        learn = not mon.jumped and not mon.active() and not irregular and not doubtful
        if self._correction is not None and moved is not None and shown is not None:
            self._correction.observe(self._given_jacobian() @ shown, moved, learn=learn, stamp=self._t)
            self._check_correction()
            self._tell_correction()
        if self._broyden is not None and moved is not None and shown is not None:
            self._broyden.observe(shown, moved, learn=learn, at_px=meas - 0.5 * moved)
            sens = self.model.friction_sensitivity_shown()
            if learn and self._friction is not None and sens is not None:
                self._friction.observe(J, sens, moved - J @ shown)
                self._friction.update(self.model, 0.5 * self.max_rate)
        self._last_meas = meas
        if meas is None:
            return self._lost(J, secondary, frame)
        self._recovered()
        unfollowed = mon.unexplained_px > self._unfollowed_bound()
        if unfollowed:
            # Evidence every frame, so that the fault cannot lapse while the account stands.
            mon.raise_fault("actuation")
        faults = mon.active()
        current = self.current_region()
        lost_regions = seen.lost_regions
        region_wait = self.sup.timer("region-lost", current is not None and current in lost_regions, self.dt)
        if region_wait:
            mon.raise_fault("region-lost", 0)
            if region_wait > mon.config.region_wait_s:
                self._skip_region(current, f"tracker lost for {mon.config.region_wait_s:.0f} s")
                self.sup.timer("region-lost", False, self.dt)
            faults = mon.active()
        stuck = self.sup.timer("actuation", "actuation" in faults, self.dt)
        # A probe that finds a stall holds still for a few frames, and the fault clears in them:
        # counted from the fault alone, a stall then restarted its count every 1.6 s and never
        # stopped the procedure (4 of 5 seeds of the stall test ran to their time limit). Once a
        # probe has called it a stall, it lasts until the spot has followed the commands for
        # longer than a probe's cycle.
        followed = self.sup.timer("actuation-clear", "actuation" not in faults and self._probe is None, self.dt)
        if followed > cfg.reach_probe_s + 1.0:
            self._stall_since = None
        stalled = stuck
        if self._stall_since is not None:
            # Up to where the spot began to follow again, if it has (a stall that ended is not
            # longer for the wait that confirms it ended). The next probe waits for the fault's own
            # count: probing the moment one ends would never let the spot show it follows.
            stalled = max(stuck, self._t - followed - self._stall_since)
        if stalled > mon.config.actuation_stop_s:
            self.sup.stop(f"the spot has not followed the commands for {stalled:.1f} s (a stalled motor, a "
                          "slipping wire, or a bright spot taken for the laser's)")
            self.done = True
            return self._emit(np.zeros(self.n), "stopped", meas, None, None, "off")
        if unfollowed:
            self._unfollowed_epoch = mon.account_epoch
        # Only an account that ran on from there counts: one started again (a window that saw the
        # spot follow a probe's motion) says nothing of where the spot was sent before.
        if self._unfollowed_epoch == mon.account_epoch and mon.unexplained_px <= mon.actuation_floor:
            # The spot is seen where the commands put it after all: what stood still was a spot
            # that is not the laser's (a false one the tracker held), not the drive.
            self._release(f"the spot is seen where the commands put it again "
                          f"({mon.unexplained_px:.1f} px off): the measurement had stuck, not the drive")
            unfollowed = False
            faults = mon.active()
        last = self._last_probe
        rested = last is None or self._t - last[1] >= cfg.reach_probe_s
        if self._probe is not None or (self.controller == "follow" and rested and
                                       (stuck > cfg.reach_probe_s or unfollowed)):
            out = self._probe_reach(J, meas, inc, stuck, frame)
            if out is not None:
                return out
            faults = mon.active()
            unfollowed = mon.unexplained_px > self._unfollowed_bound()
        if unfollowed:
            # The spot has not gone where it was sent: sending it on would drive the tool away
            # from a spot that is not the laser's, or strain a stalled one. Hold still between probes.
            self._integral[:] = 0
            self._freeze = True
            return self._emit(np.zeros(self.n), "paused", meas, None, None, "aim")
        self._check_sight(frame)
        if self.done:
            return self._emit(np.zeros(self.n), "stopped" if self.sup.stop_reason else "done", meas, None,
                              None, "off")
        # While any fault is active the reference waits: nothing is skipped, only delayed.
        self._freeze = bool(faults) or irregular
        pred = meas + J @ self.model.unseen()
        self._dead_reckoned = pred
        if self.controller == "paper":
            # The paper's law regulates the measured spot itself: no latency predictor.
            v, desired, idx = self._paper(meas, secondary)
        else:
            v, desired, idx = self._follow(pred, meas, secondary)
        off = self._runaway(meas, desired, idx)
        if self.estimating and not faults and off:
            # The estimate has gone wrong (the spot runs away from the path): identify again, from here.
            self._id = Identification(self.n, self.dt, self.max_rate, cfg.id_target_px, pulse_s=cfg.id_pulse_s,
                                      max_delay_s=cfg.max_delay_s)
            self._integral[:] = 0
            self._broyden = None
            self._offs.clear()
            self.sup.event("reidentify", f"spot {off:.0f} px from the path")
            return self._emit(np.zeros(self.n), "identify", meas, None, None, "aim")
        u = self._drive(v)
        laser = self._decide(meas, pred, u, idx, faults, lost_regions, seen.z, moved, inc, irregular,
                             seen.shift_stale)
        self._account(idx, laser)
        phase = "done" if self.done else ("paused" if faults else ("scan" if self.path.scan[idx] else "transit"))
        region = int(self.path.region[idx]) if self.path.region[idx] > 0 else None
        return self._emit(u, phase, meas, desired, region, laser)

    def _spot_expected(self):
        """(xy, within_px, min_z) for the spot search (:meth:`Perception.measure`): where the
        commands put the spot in the image to come, how far from there the monitor would take it
        for a jump, and the gate's strength for a spot: a blob fainter than the gate trusts, that
        far from there, is not the spot (the `train` look's seed 2029: JPEG noise at a residue's
        edge 21 px away taken for a spot the residue hid, a knock each time, 13 actuation faults).
        None while the drive is identified, or where the monitor has no trusted spot to go by."""
        if not self.config.faint_far_is_no_spot or (self.estimating and not self._id.finished):
            return None
        shown = self.model.motion_shown()
        J = self.jacobian
        if shown is None or J is None:
            return None
        e = self.monitor.expected_spot(J @ shown)
        return None if e is None else (e[0], e[1], self.gate.config.min_spot_z)

    @property
    def detecting(self) -> bool:
        """Whether a full detection runs in the background now (a re-detection, or a recheck)."""
        return self.perception.detecting

    def _recheck(self) -> None:
        """Schedule the periodic look for residues, and report those no planned region covers."""
        if self._recheck_every and self._frames % self._recheck_every == 0:
            self.perception.detect_now()
        det = self.perception.last_detection
        if det is None or det is self._rechecked:
            return
        self._rechecked = det
        from shapely.geometry import Point

        margin = float(self._plan0.spot_diameter_px)
        for r in det.regions:
            c = np.asarray(r.centroid, float)
            at_plan = c - np.asarray(det.shift_px)  # in the first frame, where the plan was made
            covered = any(q.polygon.distance(Point(*at_plan)) <= margin for q in self._plan0.regions)
            known = any(np.hypot(*(at_plan - u["at_first_frame_px"])) < margin for u in self.unplanned)
            if covered or known:
                continue
            score = None if r.score is None else float(r.score)
            self.unplanned.append({"t_s": self._t, "at_px": (float(c[0]), float(c[1])),
                                   "at_first_frame_px": (float(at_plan[0]), float(at_plan[1])),
                                   "area_px": float(r.area_px), "score": score})
            self.sup.event("unplanned", f"a residue at ({c[0]:.0f}, {c[1]:.0f}) px, {r.area_px:.0f} px"
                           + ("" if score is None else f", score {score:.2f}") + ", is not in the plan")

    def _missed_periods(self, stamp_s: float | None, received_s: float | None) -> bool:
        """Whether periods were missed or answered late before this step; the drive model then
        runs what the drive did meanwhile.

        The controller's own clock (``received_s``) tells it best: a camera whose latency changes
        moves the stamps, not the answers. There an answer up to half a period late still makes
        the drive's next period; the stamps of a camera that keeps time are steadier, and a gap
        in them longer than ``period_tolerance`` counts (a repeated frame is none).
        """
        cfg = self.config
        clock, last, slack = ((received_s, self._last_received, 0.5) if received_s is not None else
                              (stamp_s, self._last_stamp, cfg.period_tolerance))
        if stamp_s is not None:
            self._last_stamp = float(stamp_s)
        if received_s is not None:
            self._last_received = float(received_s)
        if clock is None or last is None or float(clock) - last <= (1.0 + slack) * self.dt:
            return False
        self.irregular_periods += 1
        missed = int(round((float(clock) - last) / self.dt)) - 1
        # The drive ran on without a new command (at most a second's worth is modelled).
        for _ in range(min(max(missed, 0), int(round(1.0 / self.dt)))):
            self.model.push(self._sent if cfg.missed_period_drive == "hold" else np.zeros(self.n))
        return True

    def _drive(self, v: np.ndarray) -> np.ndarray:
        """The command that makes the outputs move at ``v`` through the drive's lag, friction and
        play, within its limits."""
        from .task import saturate

        if self.controller == "paper":
            return saturate(v, self.max_rate)  # the paper's law sends its rates as they are
        return saturate(self.model.command_for(v), self.max_rate)

    def _per_actuator(self, values, what: str):
        if values is None:
            return None
        a = np.asarray(values, float).reshape(-1)
        if a.size == 1:
            a = np.full(self.n, float(a[0]))
        if a.shape != (self.n,) or not np.all(np.isfinite(a) & (a >= 0)):
            raise PlanningError(f"{what} must give one non-negative value per actuator ({self.n}), got {values}")
        return a

    # -- pieces of the step -----------------------------------------------------------------
    def _runaway(self, meas: np.ndarray, desired: np.ndarray, idx: int) -> float:
        """The spot's distance from the path when it is running away from it (the estimate has
        gone wrong): further than ``reidentify_px`` and 10 px further than a second ago; else 0."""
        cfg = self.config
        s_ref = float(self.path.s[idx])
        s_lo = s_ref - 60.0
        if self.controller == "paper" and self._wp > 0:
            # The paper's law heads straight for a waypoint that may lie far along a transit.
            s_lo = min(s_lo, float(self.path.s[int(self._waypoints[self._wp - 1])]) - 60.0)
        off = min(self.path.distance(meas, s_lo, s_ref + 60.0), float(np.hypot(*(meas - desired))))
        self._offs.append(off)
        past = self._offs[0] if len(self._offs) == self._offs.maxlen else off
        return off if off > cfg.reidentify_px and off > past + 10.0 else 0.0

    def _stale(self, age_s: float) -> bool:
        """Whether a frame this old is stale: older than the camera's usual latency (what the stamps
        have said so far, robustly) by more than ``stale_frames`` periods."""
        self._ages.append(age_s)
        if len(self._ages) < 10:
            return False  # the camera's usual latency is not known yet
        usual = float(np.median(self._ages))
        return age_s > usual + self.monitor.config.stale_frames * self.dt + 1e-9

    #: Gate refusals the follower answers by holding the reference: the spot is not where it should
    #: be yet, so the scan must wait for it rather than go on unlased.
    _TRACKING_REFUSALS = frozenset({"off the path", "leaving the region", "a recent slip would take it out", "jump",
                                    "settling after a jump", "weak spot", "tissue not measured"})

    def _account(self, idx: int, laser: str) -> None:
        """Scan the reference passed over without lasing is reported untreated (never skipped silently)."""
        p = self.path
        if laser == "surgical" and p.region[idx] > 0:
            self._lased.add(int(p.region[idx]))
        scan_asked = bool(p.scan[idx]) and self.gate.reason != "not asked"
        self._refused = scan_asked and laser != "surgical" and self.gate.reason in self._TRACKING_REFUSALS
        if scan_asked and laser != "surgical":
            self.gate_refusals[self.gate.reason] = self.gate_refusals.get(self.gate.reason, 0) + 1
        dry = scan_asked and laser != "surgical" and p.sigma > self._sigma_seen + 1e-9
        if dry and self._dry_from is None:
            self._dry_from, self._dry_reason = self._sigma_seen, self.gate.reason
        if self._dry_from is not None and (not dry or p.sigma - self._dry_from > 20.0):
            if p.sigma - self._dry_from > 1.0:
                region = int(p.region[p.index(self._dry_from)])
                self.sup.untreated(region if region > 0 else None, self._dry_from, p.sigma,
                                   f"the gate refused the surgical laser ({self._dry_reason})")
            self._dry_from = None
        self._sigma_seen = p.sigma

    def _decide(self, meas, pred, v, idx, faults, lost_regions, spot_z, moved, inc, irregular=False,
                tissue_unknown=False) -> str:
        """The gate's decision for this frame."""
        cfg = self.config
        on_scan = bool(self.path.scan[idx])
        region = int(self.path.region[idx]) if self.path.region[idx] > 0 else None
        # The gate asks whether the measured spot is on the path, near where the reference is
        # (the measurement is a frame old, the reference has moved on: not whether it is on it).
        s_ref = float(self.path.s[idx])
        on_path, j = self.path.nearest(meas, s_ref - cfg.gate_window_px, s_ref + 0.5)
        if not (self.path.scan[j] and self.path.region[j] == self.path.region[idx]):
            on_scan = on_scan and bool(self.path.scan[j])
        J = self.task.J
        out, motor = self.model.preview_both(v)
        step = J @ out
        end = pred + step  # where this frame's command takes the spot
        self._power = self._dose_power(step, idx, 0.5 * (pred + end), s_ref)
        sweep = np.linspace(pred, end, 5)
        if cfg.play_either_side and self.controller == "follow":
            sweep = np.vstack([sweep, self._play_corners(pred, out, motor)])
        if cfg.late_answer_bound and self.controller == "follow":
            # No transport says in advance which answer will be late, but a late one is known to
            # leave the drive running the command before for one more period: the spot ends there.
            late = pred + J @ self.model.preview(self._sent)
            sweep = np.vstack([sweep, np.linspace(pred, late, 3)[1:]])
            # Nor is it said afterwards: one of the frames the image does not show yet may have
            # been the late one, and the spot now be where that left it (seed 11 of the late-answer
            # test: the spot 5 px from where the model put it, 1 px outside, lased a frame).
            for dev in self.model.unseen_late() if self._untold_late else ():
                off = J @ dev
                if off @ off > 0.01:  # 0.1 px: within the prediction's own error
                    sweep = np.vstack([sweep, pred + off, end + off])
        fault = bool(faults) or irregular or (region is not None and region in lost_regions)
        # The prediction spans the frames the image does not show yet and this one: its error is
        # the monitor's per-frame innovation scale over that many frames (correlated when a drive
        # chatters in its play, so it adds up linearly).
        horizon = self.model.unseen_frames + 1
        mon = self.monitor
        # The follower's own predictor is what the measured error scores; the paper's law keeps the
        # extrapolated inset its reproduction was tuned with (bench seed 105 and an estimated-J run
        # went astray with the measured one).
        follow = self.controller == "follow"
        if follow and mon.prediction_samples >= cfg.prediction_min_samples:
            # Measured over the horizon itself (a drive's errors over successive frames are neither
            # independent nor fully correlated), never less than one frame's.
            pred_err = max(mon.prediction_px, mon.innovation_px)
            pred_cov = mon.prediction_cov_px2
            if np.trace(mon.innovation_cov_px2) > np.trace(pred_cov):
                pred_cov = mon.innovation_cov_px2
        else:
            pred_err = mon.innovation_px * horizon
            pred_cov = mon.innovation_cov_px2 * horizon ** 2
        self._predictions.append((self._frames + horizon, end.copy()))
        self._predicted_on = self._frames
        tail = mon.prediction_tail_px if follow and cfg.prediction_tail else None
        return self.gate.decide("surgical" if on_scan else "aim", region, tuple(meas), spot_z, on_path,
                                fault=fault, done=self.done, predicted_xy=tuple(end),
                                step_px=None if moved is None or inc is None else float(np.hypot(*(moved - inc))),
                                sweep_xy=sweep, prediction_error_px=pred_err,
                                prediction_cov_px2=pred_cov if cfg.directional_inset and follow else None,
                                prediction_tail_px=tail, tissue_unknown=tissue_unknown)

    def _play_corners(self, pred: np.ndarray, out: np.ndarray, motor: np.ndarray) -> np.ndarray:
        """Where this frame's command takes the spot if the play is not where the model has it.

        While an output sits inside its play, no image shows which side it is on: the model's
        belief follows the commands it sent, and one the drive ran otherwise (an answer that
        reached it late, untold) or a play measured wrong leaves that belief wrong. Then a motion
        the model sends into the play moves the output all the way (late-answer seed 13: the
        model expected 0.2 px, the spot went 3 px, 1 px outside). So each output may move by as
        much as its motor does: the corners of the box between the model's output motion and the
        motor's, for the (at most three) actuators where the two differ by more than 0.1 px, and
        the far corner for all of them. (The other way, an output the model says moves stopping
        short in its play, leaves the spot short of ``end``, nearer where it is: the sweep's own
        points bound that where one actuator moves it, not every corner where several do.)"""
        J = self.task.J
        cols = J * (motor - out)  # (2, n): each actuator's share the play may take or give
        size = np.hypot(cols[0], cols[1])
        big = np.flatnonzero(size > 0.1)
        if not len(big):
            return np.zeros((0, 2))
        top = big[np.argsort(size[big])[::-1][:3]]
        end = pred + J @ out
        corners = [end + cols[:, top] @ np.array(bits, float)
                   for bits in np.ndindex(*(2,) * len(top)) if any(bits)]
        if len(big) > len(top):
            corners.append(end + cols[:, big].sum(axis=1))
        return np.asarray(corners)

    def _check_predictions(self, meas, irregular: bool) -> None:
        """Score the gate's earlier predictions of where the spot would be now against the image."""
        while self._predictions and self._predictions[0][0] < self._frames:
            self._predictions.popleft()
        if not self._predictions or self._predictions[0][0] != self._frames:
            return
        _, xy = self._predictions.popleft()
        if meas is None or irregular or self.monitor.active():
            return
        # A frame measured across a suspected jump is no evidence of the error's scale, but a
        # stick-slip drive's slips are such jumps: the gate's tail bound must see them.
        self.monitor.prediction(np.asarray(meas, float) - xy, typical=not self.monitor.jumped)

    def _dose_power(self, step_px: np.ndarray, idx: int, mid_xy: np.ndarray, s_ref: float) -> float:
        """The surgical laser's power share for a frame in which the spot moves ``step_px``, its sweep
        half done at ``mid_xy``: the dose per unit length of path the nominal scan speed gives at
        the plan's power there (its dose plan, read at the path point nearest the sweep)."""
        cfg = self.config
        p = self.path
        if not cfg.dose_control or self.controller != "follow" or p.is_shot[idx]:
            return 1.0
        speed = float(np.hypot(*step_px)) / self.dt
        _, j = p.nearest(mid_xy, s_ref - cfg.gate_window_px, s_ref + cfg.gate_window_px)
        planned = float(p.power[j]) if p.scan[j] else float(p.power[idx])
        return float(np.clip(speed / cfg.scan_speed_px_s, 0.0, 1.0) * planned)

    def _identified(self, result: IdentificationResult) -> None:
        """Adopt what the start-up identification measured."""
        cfg = self.config
        self.identification = result
        self._broyden = Broyden(result.jacobian.copy(), cfg.broyden_gain, cfg.broyden_min_px,
                                weights=self.weights, origin_px=self._here, spatial=cfg.spatial_jacobian,
                                kalman=cfg.jacobian_update == "kalman", prior_rel=cfg.kalman_prior_rel,
                                spatial_rel=cfg.kalman_spatial_rel, drift_rel=cfg.kalman_drift_rel,
                                secant_noise_px=cfg.kalman_noise_px)
        if cfg.stiction is None and cfg.adapt_friction:
            self._friction = FrictionEstimator(self.n)
        delay = result.delay_frames if cfg.latency_frames is None else 1 + int(cfg.latency_frames)
        self.model.configure(delay, result.lag_s if cfg.lag_s is None else cfg.lag_s,
                             cfg.identified_backlash_share * result.backlash if cfg.backlash is None else None,
                             result.stiction if cfg.stiction is None else None)
        self.monitor.innovation_floor(2 * result.noise_px)
        # The identification saw the spot follow its pulses, which the account never saw sent.
        self.monitor.followed(at_next=True)
        self._sighted = True
        self._schedule_gains()
        self._restart_from_spot()
        bad = np.flatnonzero(~result.usable)
        self.sup.event("identified", f"{self.n} actuators in {result.duration_s:.1f} s; delay "
                                     f"{result.delay_frames} frames, lag {1000 * result.lag_s:.0f} ms"
                                     + (f"; actuators {', '.join(map(str, bad))} move the spot too little to use"
                                        if len(bad) else ""))
        if result.usable.sum() == 0 or np.linalg.matrix_rank(result.jacobian, tol=1e-9) < 2:
            self.sup.stop("the identification found no two actuators that move the spot in different "
                          "directions; check the drive and max_rate")
            self.done = True

    def _restart_from_spot(self) -> None:
        """The identification's pulses leave the spot tens of pixels from the plan's start: before
        anything of the plan is done, re-route the opening transit from where the spot is, so that
        it travels there at transit speed instead of being pulled back in a jump."""
        if self._here is None or self.path.sigma > 0 or self._wp > 0:
            return
        here = np.asarray(self._here, float) - self._plan_shift
        if np.hypot(*(here - self._plan0.start)) <= 1.0:
            return
        self._use_plan0(self._plan0.started_from(here))
        self.sup.event("replan", f"opening transit re-routed from the spot at ({here[0]:.1f}, {here[1]:.1f}) px")

    def _use_plan0(self, plan0: Plan) -> None:
        """Follow ``plan0`` (in the first frame's coordinates) from now on, moved by the tissue's
        shift so far: a new path from its start (the caller places the reference), its speed
        profile set on the next step, the paper's waypoints made again."""
        self._plan0 = plan0
        self.plan = plan0.translated(*self._plan_shift) if np.any(self._plan_shift) else plan0
        self.path = PathReference(self.plan)
        self._profiled = False
        if self._waypoints is not None:
            self._waypoints = self._make_waypoints()

    def _schedule_gains(self) -> None:
        """Slower feedback for a much slower loop: kp and ki were tuned for a loop whose delay and
        lag add up to ``gain_delay_ref_s``; with the latency predictor they hold up to twice that
        (family seeds 0-39); beyond, a drive gets proportionally less gain (and ki the square of
        it), or the predictor's errors would be amplified into a limit cycle."""
        cfg = self.config
        if self.controller != "follow":
            return
        slow = (self.model.delay * self.dt + self.model.lag_s) / cfg.gain_delay_ref_s
        share = 1.0 if slow <= 2.0 else 2.0 / slow
        self.task.gain = cfg.kp * share
        self._ki = cfg.ki * share * share

    def _check_jacobian(self, J: np.ndarray) -> np.ndarray:
        if J.shape != (2, self.n) or not np.all(np.isfinite(J)):
            raise PlanningError(f"the Jacobian must be a finite (2, {self.n}) array of px per actuator unit, "
                                f"got shape {J.shape}")
        return J

    def _drive_cap(self, J: np.ndarray) -> np.ndarray:
        """Per path sample: the fastest speed (px/s) the drive makes along the path there, with headroom."""
        from .task import weighted_pinv

        P = weighted_pinv(J, self.weights).matrix  # (n, 2)
        rates = np.abs(self.path.tangent @ P.T) / self.max_rate[None, :]  # per px/s of speed
        need = np.maximum(rates.max(axis=1), 1e-12)
        return self.config.drive_headroom / need

    def _set_profile(self, J: np.ndarray | None = None) -> None:
        cfg = self.config
        J = self.jacobian if J is None else J
        cap = None if J is None else self._drive_cap(J)
        self.path.set_profile(cfg.scan_speed_px_s, cfg.transit_speed_px_s, cfg.lateral_accel_px_s2, cfg.accel_px_s2,
                              cfg.min_speed_px_s, cap)
        self._cap_J = None if J is None else J.copy()
        self._profiled = True

    def _update_cap(self, J: np.ndarray) -> None:
        """Re-profile when the Jacobian in use has drifted from the one the profile was made with."""
        if self._cap_J is None or self._frames % 25:
            return
        change = np.linalg.norm(J - self._cap_J) / max(np.linalg.norm(self._cap_J), 1e-12)
        if change > 0.15:
            self._set_profile(J)

    def _tissue(self, frame: np.ndarray, shift: np.ndarray | None) -> None:
        """Follow the tissue: re-plan when it comes to rest after moving, or has drifted slowly."""
        mon = self.monitor
        if mon.tissue(shift):
            self._replan(self._tissue_shift(frame))
        elif shift is not None and not (mon.active() & {"tissue-moving"}) and \
                np.hypot(*(mon.settled_shift() - self._plan_shift)) > 1.0 and \
                np.hypot(*(mon.settled_shift() - self._drift_checked)) > 0.5:
            # A slow drift, never fast enough to be seen moving (checked once per half pixel of
            # the running estimate: it can be a pixel off where the precise one is not).
            self._drift_checked = mon.settled_shift()
            self._replan(self._tissue_shift(frame))

    def _in_glint(self, frame: np.ndarray | None) -> bool:
        """Does a specular glint lie within a spot diameter of where the model puts the unseen spot?

        A glint saturates every channel, so a spot over it has no colour to be found by: that
        explains an unseen spot, however long the glint is along the path. Away from any glint,
        an unseen spot is lost (knocked out of view, a dead laser).
        """
        p = self._dead_reckoned
        if frame is None or p is None or self._knocked or not np.all(np.isfinite(p)):
            return False
        h, w = frame.shape[:2]
        r = float(self.plan.spot_diameter_px)
        x0, x1 = int(np.floor(p[0] - r)), int(np.ceil(p[0] + r)) + 1
        y0, y1 = int(np.floor(p[1] - r)), int(np.ceil(p[1] + r)) + 1
        if x1 <= 0 or y1 <= 0 or x0 >= w or y0 >= h:
            return False
        xa, ya = max(0, x0), max(0, y0)
        crop = frame[ya:min(h, y1), xa:min(w, x1)]
        yy, xx = np.mgrid[ya:ya + crop.shape[0], xa:xa + crop.shape[1]]
        near = (xx - p[0]) ** 2 + (yy - p[1]) ** 2 <= r * r
        return bool((glint_mask(crop, self.detector) & near).any())

    def _settle_correction(self, faults: set[str]) -> None:
        """Every frame: the correction's secants of the last ``refine_defer_s`` are undone on a
        fault that puts the image in doubt (a spot lost or hidden, glare, the tissue moving: what
        they measured may be a false spot's motion, which the monitor objects to up to a second
        late; a secant refused undoes them too, in :class:`Broyden`), and confirmed once that
        long has passed without one. An actuation fault undoes nothing: a calibration's error
        raises it, and the correction is what answers it."""
        c = self._correction
        if c is None or not c.provisional:
            return
        if faults - {"operator-pause", "actuation"}:
            c.undo()
        elif c.release(self._t - self.config.refine_defer_s):
            self._tell_correction()
        if c.undone != self._undone_seen:
            self._undone_seen = c.undone
            # Applied on what was undone: judge it again on what is left.
            self._correcting = False
            self._check_correction()

    def _tell_correction(self) -> None:
        """Once, when the correction learnt for a given Jacobian is known to within 0.05 both ways
        and passes 5 degrees of rotation or 10 % of scale: say so, for the calibration is off by
        that much."""
        # Told of what is confirmed (the last ``refine_defer_s`` may yet be undone), once known in
        # both directions: after a transit along one, the other is still the prior.
        C, P = self._correction.confirmed
        if self._corrected_told or not self._correcting or self._correction.spread(P) > 0.05:
            return
        U, sv, Vt = np.linalg.svd(self._corrected(C))
        R = U @ Vt
        deg = float(np.degrees(np.arctan2(R[1, 0], R[0, 0])))
        if abs(deg) > 5.0 or np.any(np.abs(sv - 1.0) > 0.1):
            self._corrected_told = True
            self.sup.event("jacobian-corrected",
                           f"the spot moves {deg:+.0f} degrees and x{sv.max():.2f} / x{sv.min():.2f} from where the "
                           "given Jacobian puts it: steering with it corrected (check the camera's calibration)")

    def _lost(self, J: np.ndarray, secondary, frame: np.ndarray | None = None) -> Command:
        """No spot this frame: coast on the model for a while (aim only), then wait; stop when it lasts.

        The spot unseen for longer than ``spot_hidden_s`` is a fault (``spot-lost``) unless a glint
        where the model puts it explains it; either way the stop comes after ``lost_stop_s``. A spot
        never seen yet is searched for (:meth:`_search_unseen`) as start-up: phase ``identify``, no
        fault, nothing counted against a region, the same stop.
        """
        cfg, mon = self.config, self.monitor
        self._integral[:] = 0
        lost = self.sup.timer("spot-lost", True, self.dt)
        # A spot never seen yet was not lost: finding it is the start-up's (phase ``identify``, as
        # an estimated Jacobian's identification and the first sight's confirmation are). Reported
        # as lost, the search raised a `spot-lost` fault in fault-free runs, paused the start for
        # the fault's hold, and its motion counted as path error (`held-out` 2011: 1 fault event,
        # 2.6 s of "procedure" before the first transit).
        startup = self._here is None and not self._knocked
        phase = "identify" if startup else "lost"
        if lost > mon.config.spot_hidden_s and not startup and not self._in_glint(frame):
            mon.raise_fault("spot-lost")
        if lost > mon.config.lost_stop_s:
            if startup:
                self.sup.stop(f"laser spot never seen in {lost:.1f} s of search: check that the aiming beam is on, "
                              "in the camera's view, and of the colour set (detector.spot_colour)")
            else:
                self.sup.stop(f"laser spot not seen for {lost:.1f} s (out of view or hidden)")
            self.done = True
            return self._emit(np.zeros(self.n), "stopped", None, None, None, "off")
        if not startup:
            if self._lost_from is None:
                self._lost_from = self.path.sigma
            self._count_lost()
        if startup and frame is not None and self.controller == "follow":
            # Never seen yet (a beam too faint for its colour to be told, hidden under a glint):
            # move the drive a little, aiming laser only, and look for the light that moves.
            found = self._search_unseen(J, frame)
            if found is not None:
                return found
        if self._dead_reckoned is None or self._knocked:
            # After a knock the interlock reported, the model's dead reckoning knows nothing of where
            # the spot was thrown: coasting would drive it on from a wrong place (out of view, even).
            # Hold still until it is seen again.
            return self._emit(np.zeros(self.n), phase, None, None, None, "aim")
        self._dead_reckoned = self._dead_reckoned + J @ self.model.last()
        if lost > cfg.lost_coast_s:
            # Still unseen after the coast (a glint larger than the coast, or a drive that went
            # elsewhere than the model says): go back to where the spot was last seen, where it
            # was visible, rather than wait blind until the procedure stops (family member 2059).
            # There, a spot still unseen sits in a glint the last (glint-biased) measurement was
            # beside (family member 4151 waited blind 2 s and stopped): search round that point,
            # one spot diameter out, then two, the aiming laser only.
            target = self._search_target()
            if target is None:
                return self._emit(np.zeros(self.n), "lost", None, None, None, "aim")
            if np.hypot(*(target - self._dead_reckoned)) < 0.5:
                self._search_k += 1
                target = self._search_target()
            v = self.task.compute(self._dead_reckoned, np.asarray(target, float), np.zeros(2), secondary)
            return self._emit(self._drive(v), "lost", None, np.asarray(target, float), None, "aim")
        # The reference moves on for a moment, which takes the spot out of a glint that hid it;
        # then it waits (a spot knocked out of view must not skip the path). What it moved over
        # is revisited once the spot is back (:meth:`_recovered`).
        self._freeze = lost > cfg.lost_advance_s
        # The gate's refusal of the last seen frame held the reference for a spot that would catch
        # up; unseen, it catches up with nothing, and the coast must move on out of the glint.
        self._refused = False
        if self.controller == "paper":
            v, desired, _ = self._paper(self._dead_reckoned, secondary, seen=False)
        else:
            v, desired, _ = self._follow(self._dead_reckoned, None, secondary)
        return self._emit(self._drive(v), "lost", None, desired, None, "aim")

    def _count_lost(self) -> None:
        """Count this frame against the region the reference is in; where the spot has been lost
        there for ``region_lost_s`` in all, the rest of that region is left (:meth:`_leave_rest`)."""
        rid = self.current_region()
        if rid is None or self.config.region_lost_s <= 0 or rid in self._left or rid in self.sup.skipped:
            return
        self._lost_in[rid] = self._lost_in.get(rid, 0.0) + self.dt
        if self._lost_in[rid] >= self.config.region_lost_s:
            self._leave_rest(rid, f"the spot was lost on it for {self._lost_in[rid]:.1f} s in all (the camera cannot "
                                  "show it there: a residue near saturation, or under glare)")

    def _leave_rest(self, rid: int, reason: str) -> None:
        """Leave the rest of region ``rid``, begun, from where the reference is: the path runs on
        from there by one transit to the next region (:meth:`Plan.leaving_region`), and what was
        left is reported (the region as skipped, untreated, where the surgical laser had not yet
        been on in it; else as treated in part). Lost on such a region again and again, the spot
        was coasted, searched for, found wrong and probed for two minutes, and a stall stopped the
        procedure with the regions after it untreated (`train-raw` 2014: 13 % of the residue
        treated)."""
        if self.controller != "follow":
            return
        self._left.add(rid)
        at = self.path.pts[self._ref_index()]
        try:
            plan0 = self._plan0.leaving_region(rid, at - self._plan_shift)
        except PlanningError:
            self._skip_region(rid, reason)
            return
        sigma = self.path.sigma
        self._use_plan0(plan0)
        near = np.hypot(*(self.path.pts - at).T) + 1e-3 * np.abs(self.path.s - sigma)
        self._place_reference(float(self.path.s[int(np.argmin(near))]))
        self._lost_from = None  # what the coast passed over is in the part left, reported as such
        if rid in self._lased:
            self.sup.part(rid, f"{reason}: the rest of it is left out of the path")
        else:
            # Left before the surgical laser was ever on in it: untreated, not "treated in part"
            # (`train` 2023: a third of the residue reported as partly treated, 0 % of it treated).
            self.sup.skip(rid, f"{reason}: nothing of it was treated before it was left")
        self.sup.event("replan", f"region {rid}: the rest of its path left, one transit on to the next")

    #: Search offsets round the last seen point, in spot diameters: the point itself, then six
    #: round it one diameter out, then six two out (staggered).
    _SEARCH = np.vstack([[0.0, 0.0]] + [r * np.array([np.cos(a), np.sin(a)]) for r, a0 in ((1.0, 0.0), (2.0, np.pi / 6))
                                       for a in a0 + np.arange(6) * np.pi / 3])

    def _search_target(self) -> np.ndarray | None:
        """Where the search for a spot lost after the coast goes now (None: nowhere known)."""
        if self._here is None:
            return None
        k = min(self._search_k, len(self._SEARCH) - 1)
        return np.asarray(self._here, float) + float(self.plan.spot_diameter_px) * self._SEARCH[k]

    def _recovered(self) -> None:
        """The spot is seen again: go back over the stretch of scan the reference coasted over."""
        self._search_k = 0
        if self.sup.elapsed("spot-lost") > self.monitor.config.actuation_window_s:
            # Lost longer than the window test looks back, the spot was coasted and searched for:
            # the account of unfollowed motion starts again where it is seen now. Run on, the
            # path commanded meanwhile (to and fro, 300 px) widened its bound to 150 px, and a
            # still blob taken for the spot just found drove the tool 280 px away before the
            # hold (`bright-raw` 2001, the probe's search off).
            self.monitor.followed()
        self.sup.timer("spot-lost", False, self.dt)
        self._knocked = False
        if self._lost_from is None:
            return
        a, b = self._lost_from, self.path.sigma
        self._lost_from = None
        if b <= a + 1e-9:
            return
        ia, ib = self.path.index(a), self.path.index(b)
        if not self.path.scan[ia:ib + 1].any():
            return
        region = next((int(r) for r in self.path.region[ia:ib + 1] if r > 0), None)
        if self.controller != "follow":
            # The paper's law has no way back along its waypoints: what it coasted over is untreated.
            self.sup.untreated(region, a, b, "coasted over while the spot was lost")
            return
        if any(a < hi and b > lo for lo, hi in self._revisited):
            # Lost again over a stretch already revisited (a glint that swallows the spot there):
            # it stays untreated, and the report says so.
            self.sup.untreated(region, a, b, "the spot was lost there twice")
            return
        self._revisited.append((a, b))
        self.path.sigma = a
        self._integral[:] = 0
        self.sup.event("revisit", f"going back over {b - a:.1f} px coasted while the spot was lost")

    def _probe_reach(self, J: np.ndarray, meas: np.ndarray, inc, stuck_s: float,
                     frame: np.ndarray | None = None) -> Command | None:
        """After a lasting actuation fault (``stuck_s`` seconds so far): can the drive move the spot
        back? If not, it is a stall, unless another light in the view moved as the probe told the
        spot to (``frame``, this period's image, against the one the probe began on): then the spot
        measured was not the laser's, and the tracker follows the one that moved. If it can, can it
        also take the spot on past where it was stuck? Then the fault has passed (a stall that ended
        while its fault was still being counted); else the target is out of reach."""
        cfg = self.config
        pr = self._probe
        if pr is None:
            away = -self._last_push
            if self._last_probe is not None and self._last_probe[2]:
                # After a stall's verdict the next probe goes the other way: whatever the drive did
                # in the last one (a spot that is not the laser's shows nothing), it is undone.
                away = -self._last_probe[0]
            if np.hypot(*away) < 1e-9:
                return None
            d = away / np.hypot(*away)
            self._probe = pr = {"dir": d, "frames": 0, "pred": 0.0, "start": meas.copy(), "region":
                                self.current_region() or self.next_region(), "onset_s": self._t - stuck_s,
                                "back": None, "fwd": 0.0, "moved": np.zeros(2),
                                "frame": None if frame is None else frame.copy(),
                                "shift": self.perception.shift_px}
            self.sup.event("probe", "actuation fault for more than "
                                    f"{cfg.reach_probe_s:.1f} s: testing whether the drive can move the spot back")
        pr["frames"] += 1
        n_cmd = max(1, int(round(0.4 / self.dt)))
        settle = self.model.delay + 2
        if pr["back"] is None:
            if pr["frames"] <= n_cmd:
                u, step = self._probe_step(J, pr["dir"])
                pr["moved"] += step
                pr["pred"] += float(pr["dir"] @ step)
                return self._emit(u, "probe", meas, None, None, "aim")
            if pr["frames"] <= n_cmd + settle:
                return self._emit(np.zeros(self.n), "probe", meas, None, None, "aim")
            seen = float(pr["dir"] @ (meas - pr["start"]))
            if not (pr["pred"] > 1.0 and seen > 0.5 * pr["pred"]):
                found = self._relocate(pr, frame, meas)
                if found is not None:
                    return found
                self._probe = None
                self._last_probe = (pr["dir"], self._t, True)
                self.sup.event("probe", f"the spot moved {seen:.1f} px of {pr['pred']:.1f} px predicted: a stall")
                if self._stall_since is None:
                    self._stall_since = pr["onset_s"]
                return None
            # It came back. A target out of reach stops the spot where it was stuck again; a drive
            # whose stall has ended (the fault's count outlasts it) takes it on past that point.
            pr["back"], pr["frames"] = seen, 0
        if pr["frames"] <= 2 * n_cmd:
            u, step = self._probe_step(J, -pr["dir"])
            pr["fwd"] += float(-pr["dir"] @ step)
            return self._emit(u, "probe", meas, None, None, "aim")
        if pr["frames"] <= 2 * n_cmd + settle:
            return self._emit(np.zeros(self.n), "probe", meas, None, None, "aim")
        self._probe = None
        self._last_probe = (pr["dir"], self._t, False)
        self._actuation_cleared()  # it came back as commanded
        beyond = float(-pr["dir"] @ (meas - pr["start"]))
        rid = pr["region"]
        if beyond > max(1.0, 0.3 * (pr["fwd"] - pr["back"])):
            self.sup.event("probe", f"the spot came back {pr['back']:.1f} px and went {beyond:.1f} px past where it "
                                    "was stuck: the drive follows again")
            return None
        if rid is not None:
            self._skip_region(rid, "beyond the drive's reach (the spot would not go further, but came back)")
        else:
            self.sup.event("unreachable", "the path beyond here is out of the drive's reach")
        return None

    def _release(self, why: str) -> None:
        """End a probe, a hold and a stall's count: the spot follows the commands."""
        self._probe = None
        self._unfollowed_epoch = None
        self._last_probe = None
        self._actuation_cleared()
        self.sup.event("probe", why)

    def _actuation_cleared(self) -> None:
        """The spot follows the commands again: the actuation fault, its count, a stall's, the
        monitor's motion window and its account of unexplained motion all start afresh."""
        self.sup.timer("actuation", False, self.dt)
        self.monitor._until.pop("actuation", None)
        self.monitor.motion(None, None)
        self.monitor.followed()
        self._stall_since = None

    #: How much better the late answer's motion must explain a frame than the motion sent, and
    #: how far (px) apart the two must be, least, for the frame to count as one the drive ran late.
    _LATE_FIT = 0.35
    _LATE_APART_PX = 1.0

    def _watch_untold_late(self, moved, inc, J: np.ndarray) -> None:
        """Whether the image shows a frame the drive ran late that nobody told of
        (:meth:`drive_ran`): the spot moved as the command before would have moved it, not as the
        one sent. Once seen, the gate allows from then on for the frames the image does not show
        yet having been late (``late_answer_bound``): their doubt costs time on a drive whose
        commands differ much from frame to frame (a lag, a play taken up at once: family members
        5391 and 5393 took 1.9x and 1.5x as long with it always on), so only a loop that shows late
        answers pays it. The test never fired on those members (no late answers); on the
        late-answer scenario's seeds 5, 11 and 13 it fired 1-12 times in 60 s."""
        if moved is None or inc is None or self._untold_late:
            return
        dev = self.model.late_shown()
        if dev is None:
            return
        off = J @ dev
        apart = float(np.hypot(*off))
        if apart < max(self._LATE_APART_PX, 4.0 * self.monitor.innovation_px):
            return
        if float(np.hypot(*(moved - inc - off))) < self._LATE_FIT * float(np.hypot(*(moved - inc))):
            self._untold_late = True
            self.sup.event("late", "the drive ran a command late that nobody told of (the image shows the spot "
                                   "moved as the command before would have moved it): the gate allows for late "
                                   "answers it is not told of from now on; a transport that knows should say so "
                                   "(drive_ran)")

    def _account_motion(self, inc, meas, irregular: bool) -> None:
        """Give the monitor's account of unexplained motion this frame's commanded image motion
        and measured spot. A missed period moved the drive by what the model can only guess,
        and the image shows it ``delay`` frames later: the account starts again after that."""
        if irregular:
            self._unaccounted = self.model.delay + 1
        if self._unaccounted > 0:
            self._unaccounted -= 1
            self.monitor.followed(at_next=True)
        # A probe's to and fro (and a hold) is no travel: counted, it would loosen the bound it
        # answers to, and every probe would let the drive on further.
        holding = self._probe is not None or self._unfollowed_epoch == self.monitor.account_epoch
        self.monitor.commanded(inc, meas, travel=not holding)

    def _unfollowed_bound(self) -> float:
        """How far (px) the commands may have moved the spot beyond where it is seen to go before
        the drive holds still: ``unfollowed_spots`` diameters, twice the window test's floor, or
        the window test's share of the path commanded since (``actuation_tolerance``: a drive
        that goes half the way it is sent follows; a model's error grows with the path, a spot
        that does not follow errs by all of it), whichever is largest."""
        mon = self.monitor
        return max(self.config.unfollowed_spots * float(self.plan.spot_diameter_px), 2.0 * mon.actuation_floor,
                   mon.config.actuation_tolerance * mon.travel_px)

    def _probe_step(self, J: np.ndarray, direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One frame of a reach probe: the drive command that moves the spot along ``direction``
        at 20 px/s (within the rate limits), and the image motion the model expects of it ((dx, dy) px)."""
        from .task import saturate

        v = saturate(self.task.rates_for(direction * self._PROBE_SPEED_PX_S), self.max_rate)
        u = self._drive(v)
        return u, J @ self.model.preview(u)

    #: How fast a reach probe and a search by motion move the spot (px/s).
    _PROBE_SPEED_PX_S = 20.0
    #: The start-up search's image directions (known Jacobian): out and back along x, then y.
    _SEARCH_DIRS = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])

    def _search_unseen(self, J: np.ndarray | None, frame: np.ndarray) -> Command | None:
        """A spot never seen yet, searched by its motion: each try keeps the frame it begins on,
        moves the drive, aiming laser only (with ``J``: 8 px out along x and back at a probe's
        speed, then along y and on as far as the tracker needs to judge the light that moved by
        the light it adds, :attr:`Perception.relocate_motion_px`, 17 px for a 5 px spot; without:
        one pulse of one actuator at a share of its declared rate, both ways, each actuator in
        turn, the share growing from the identification's first, 0.05, by 3x), waits for the
        image to show it, and asks the perception for a light that moved so
        (:meth:`Perception.relocate_spot`). Found, the tracker follows it and this frame holds
        still; the command of this frame otherwise (None: the search is off). The lost spot's
        stop (model) or the identification's give-up (estimated) bounds it as before. Its frames
        are the start-up's (phase ``identify``): a spot never seen was not lost."""
        if not self.config.relocate_by_motion:
            return None
        sr = self._search
        if sr is None or sr["frames"] >= sr["length"]:
            if sr is not None:
                found = self.perception.relocate_spot(sr["frame"], frame, sr["moved"] if J is not None else None,
                                                      None, sr["shift"])
                if found is not None:
                    self._search = None
                    at = np.array(found.xy, float)
                    self._here = at
                    self._sighted = True  # found by the motion the drive gave it
                    self._last_meas = None
                    self.sup.event("relocated", f"a spot no search had seen was found at ({at[0]:.0f}, {at[1]:.0f}) "
                                                "px by the motion the drive gave it")
                    return self._emit(np.zeros(self.n), "identify", at, None, None, "aim")
            k = 0 if sr is None else sr["k"] + 1
            if J is not None:
                # The first two tries 8 px out and back, as a reach probe moves; the next ones far
                # enough for the tissue where the spot arrives to have been seen without it in the
                # frame the try began on: a faint beam (soft-raw 2011: its colour 35 sigmas clear,
                # its channel's rise 14, under the faint search's 20) is then told by the light it
                # adds. 8 px left that tissue under the spot's memory keep-out, and the spot was
                # never found; every try that far cost the spots found at 8 px path error (soft-raw
                # 2019: 20.6 -> 38.2 µm mean).
                reach = 8.0 if k < 2 else max(8.0, self.perception.relocate_motion_px)
                P = max(1, int(np.ceil(reach / self._PROBE_SPEED_PX_S / self.dt - 1e-9)))
                settle = self.model.delay + 2
            else:
                P = self._id.pulse_frames
                settle = self._id.max_delay + 2 * P
            sr = self._search = {"k": k, "frames": 0, "length": P + settle, "pulse": P, "moved": np.zeros(2),
                                 "frame": frame.copy(), "shift": self.perception.shift_px}
        sr["frames"] += 1
        if sr["frames"] > sr["pulse"]:
            return self._emit(np.zeros(self.n), "identify", None, None, None, "aim")
        k = sr["k"]
        if J is not None:
            u, step = self._probe_step(J, self._SEARCH_DIRS[k % len(self._SEARCH_DIRS)])
            sr["moved"] += step
            return self._emit(u, "identify", None, None, None, "aim")
        # Each actuator out and back, then the next; then all again at three times the share.
        i, sign, share = (k // 2) % self.n, 1.0 if k % 2 == 0 else -1.0, 0.05 * 3.0 ** (k // (2 * self.n))
        v = np.zeros(self.n)
        v[i] = sign * min(1.0, share) * float(self.max_rate[i])
        return self._emit(v, "identify", None, None, None, "aim")

    def _relocate_identifying(self, frame: np.ndarray | None, meas: np.ndarray | None) -> Command | None:
        """A growing pulse of the identification did not move the spot measured: if a spot-sized
        light went and came over the pulse (its motion not known yet, at most 8 spot diameters),
        that is the laser's spot, and the identification starts again on it."""
        if frame is None or meas is None or self._id_frame is None or not self.config.relocate_by_motion:
            return None
        before, shift = self._id_frame
        found = self.perception.relocate_spot(before, frame, None, meas, shift)
        if found is None:
            return None
        at = np.array(found.xy, float)
        cfg = self.config
        self.sup.event("relocated", f"the spot measured at ({meas[0]:.0f}, {meas[1]:.0f}) px stood still through an "
                                    f"identification pulse, and a light at ({at[0]:.0f}, "
                                    f"{at[1]:.0f}) px moved: that is the laser's spot; identifying again from there")
        self._id = Identification(self.n, self.dt, self.max_rate, cfg.id_target_px, pulse_s=cfg.id_pulse_s,
                                  max_delay_s=cfg.max_delay_s)
        self._id_frame = None
        self._here = at
        return self._emit(np.zeros(self.n), "identify", at, None, None, "aim")

    def _relocate(self, pr: dict, frame: np.ndarray | None, meas: np.ndarray) -> Command | None:
        """A probe moved the drive and the spot measured did not move: if another spot-sized light
        in the view went and came as the probe told the spot to (the frame it began on against
        ``frame``), the spot measured was not the laser's (a glint, a white blob) and the drive
        follows: the tracker takes the light that moved, the stall's count and the account of
        unfollowed motion start again, and this frame holds still (aiming laser only)."""
        if frame is None or pr.get("frame") is None or not self.config.relocate_by_motion:
            return None
        found = self.perception.relocate_spot(pr["frame"], frame, pr["moved"], meas, pr["shift"])
        if found is None:
            return None
        at = np.array(found.xy, float)
        self._release(f"the spot measured at ({meas[0]:.0f}, {meas[1]:.0f}) px stood still while the probe moved the "
                      f"drive, and a light at ({at[0]:.0f}, {at[1]:.0f}) px moved as the spot was told to: "
                      "that is the laser's spot, the other a decoy")
        self.sup.event("relocated", f"spot taken at ({at[0]:.1f}, {at[1]:.1f}) px, "
                                    f"{np.hypot(*(at - meas)):.0f} px from the one that stood still")
        self._last_meas = None  # the jump is no motion of the spot's
        self._dead_reckoned = None
        self._here = at
        self._sighted = True
        self._integral[:] = 0
        return self._emit(np.zeros(self.n), "probe", at, None, None, "aim")

    #: How far each try of :meth:`_confirm_sight` moves the spot at least (px), and how many it makes.
    _CONFIRM_PX = 8.0
    _CONFIRM_TRIES = 4

    def _confirm_sight(self, J: np.ndarray, meas: np.ndarray | None, frame: np.ndarray | None) -> Command | None:
        """The first spot seen, confirmed by the motion the drive gives it before it is steered
        on (``confirm_sight``): each try keeps the frame it begins on, moves the spot as far as the
        tracker needs to judge a light that moved (:attr:`Perception.relocate_motion_px`, 17 px for
        a 5 px spot) at a probe's speed (towards the reference, then back, then across),
        aiming laser only, waits for the image to show it, and checks that the spot measured went
        where the model put it; else asks the perception for the light that moved so
        (:meth:`Perception.relocate_spot`), the one measured then a decoy. This frame's command
        while a try runs, None once the spot is confirmed or the tries are spent (steering goes
        on with ``meas``)."""
        cfg = self.config
        if (not cfg.confirm_sight or self.controller != "follow" or self.estimating or self._knocked
                or frame is None or not cfg.relocate_by_motion):
            self._sighted, self._sight = True, None
            return None
        sc = self._sight
        d = float(self.plan.spot_diameter_px)
        if sc is None:
            self._search = None
            to = self.path.here - meas
            u = to / np.hypot(*to) if np.hypot(*to) > 1.0 else np.array([1.0, 0.0])
            # Far enough for where the spot arrives to have been seen without it in the frame the
            # try began on: a light that moved less stays within the tissue memory's keep-out and
            # cannot be followed by the light it adds (`train` 2015: relocated after 8 px, then lost).
            reach = max(self._CONFIRM_PX, self.perception.relocate_motion_px)
            P = max(1, int(np.ceil(reach / self._PROBE_SPEED_PX_S / self.dt - 1e-9)))
            sc = self._sight = {"k": 0, "dirs": [u, -u, np.array([-u[1], u[0]]), np.array([u[1], -u[0]])],
                                "frames": 0, "pulse": P, "length": P + self.model.delay + 2}
        if sc["frames"] == 0:
            sc.update(start=None if meas is None else meas.copy(), moved=np.zeros(2), frame=frame.copy(),
                      shift=self.perception.shift_px)
        sc["frames"] += 1
        if sc["frames"] <= sc["pulse"]:
            u, step = self._probe_step(J, sc["dirs"][sc["k"]])
            sc["moved"] += step
            return self._emit(u, "identify", meas, None, None, "aim")
        if sc["frames"] < sc["length"]:
            return self._emit(np.zeros(self.n), "identify", meas, None, None, "aim")
        moved = sc["moved"]
        tol = max(d, 0.5 * float(np.hypot(*moved)))
        if meas is not None and sc["start"] is not None and np.hypot(*(meas - sc["start"] - moved)) <= tol:
            self._confirmed(f"the spot at ({meas[0]:.0f}, {meas[1]:.0f}) px moved as the drive was told to "
                            "move it: it is the laser's")
            return None
        still = None
        if meas is not None and sc["start"] is not None and np.hypot(*(meas - sc["start"])) <= d:
            still = meas
        found = self.perception.relocate_spot(sc["frame"], frame, moved, still, sc["shift"])
        if found is not None:
            at = np.array(found.xy, float)
            was = "" if meas is None else f" ({np.hypot(*(at - meas)):.0f} px from the spot measured)"
            self._here = at
            self.sup.event("relocated", f"spot taken at ({at[0]:.1f}, {at[1]:.1f}) px by the motion the drive gave it")
            self._confirmed(f"a light at ({at[0]:.0f}, {at[1]:.0f}) px moved as the drive was told to move the "
                            f"spot{was}: that is the laser's spot")
            return self._emit(np.zeros(self.n), "identify", at, None, None, "aim")
        if sc["k"] + 1 < self._CONFIRM_TRIES:
            sc["k"] += 1
            sc["frames"] = 0
            return self._confirm_sight(J, meas, frame)
        self._confirmed("no light moved as the drive was told to move the spot: the spot seen is steered on "
                        "as it is", event="unconfirmed")
        return None

    def _confirmed(self, why: str, event: str = "sighted") -> None:
        """End the first sight's confirmation: the motion it gave the drive is no one's to account for."""
        self._sighted, self._sight = True, None
        self._last_meas = None
        self._dead_reckoned = None
        self._integral[:] = 0
        self._actuation_cleared()
        self.sup.event(event, why)
        self._restart_from_spot()

    def _check_sight(self, frame: np.ndarray | None) -> None:
        """Plan the next region to treat on the part of it the camera can show the aiming beam on,
        where it cannot on more than ``max_blind_share`` of it: there every pixel the spot would
        cover has the beam's channel within ``min_headroom`` of clipping in ``frame`` (a white
        residue in strong light, `bright-raw`). Its path is made again over the seeable part (where
        the spot fits), and the rest of it is reported untreated; with no such part it is left out
        of the path whole. And the one after, until one can be seen on. Checked once per region,
        when the reference sets off for it (the light and the view as they are then).
        Unchecked, the spot vanished on such a residue, the search after it took a glint 160 px off
        for it and the procedure stopped as a stall with nothing treated (closed loop `bright-raw`
        seed 2012); left out whole, a residue 69 % clipped was not treated at all, planned on its
        seeable part 39 % of it was (`bright-raw` 2036). Where what can be seen is narrower than the
        spot (`bright-raw` 2028's first residue, 85 % clipped, whose rim the loop once treated 61 %
        in passes coasted half blind), nothing is left to plan and the region is left out whole."""
        if frame is None or self.config.max_blind_share >= 1.0:
            return
        while not self.done:
            rid = self.next_region()
            if rid is None or rid in self._sight_checked:
                return
            self._sight_checked.add(rid)
            seen = self._seeable(rid, frame)
            if seen is None:
                return
            share, parts, origin = seen
            colour = self.perception.spot_colour
            what = "every channel" if colour == "auto" else f"the {colour} aiming beam's channel"
            cause = (f"the camera clips it (on {100 * share:.0f} % of it every pixel the spot would cover saturates "
                     f"{what}: the spot cannot be seen there)")
            todo = "lower the exposure or the light and plan again"
            if parts and self._route_parts(rid, parts, origin, share):
                self.sup.part(rid, f"{cause}: that part is left out of the path; {todo} to treat it")
                return
            reason = f"{cause}: {todo}"
            if not self._route_past(rid):
                self._skip_region(rid, reason)
            else:
                self.sup.skip(rid, reason)

    def _seeable(self, rid: int, frame: np.ndarray):
        """Region ``rid`` as the camera shows the beam on it in ``frame``: None where it hides the
        beam on at most ``max_blind_share`` of it, else (that share, the parts of it a spot can be
        seen on whole, as regions in the current frame's pixels, the window's origin)."""
        region = self.plan.region(rid)
        h, w = frame.shape[:2]
        d = float(self.plan.spot_diameter_px)
        pad = int(np.ceil(d))
        pts = np.asarray(region.contour, float).reshape(-1, 2)
        x0, y0 = (max(0, int(np.floor(v)) - pad) for v in pts.min(axis=0))
        x1 = min(w, int(np.ceil(pts[:, 0].max())) + 1 + pad)
        y1 = min(h, int(np.ceil(pts[:, 1].max())) + 1 + pad)
        if x1 <= x0 or y1 <= y0:
            return None
        inside = rasterise_region(region.contour, region.holes, (y1 - y0, x1 - x0), (x0, y0)) > 0
        if not inside.any():
            return None
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (pad | 1, pad | 1))
        blind = beam_blind(frame[y0:y1, x0:x1], self.perception.spot_colour, self.config.min_headroom)
        # A spot is lost only where every pixel it covers is blind: scattered clipped texture leaves
        # its rim to be seen by (`bright-raw` 2011: a residue 39 % clipped, treated 97 %).
        blind = cv2.erode(blind.astype(np.uint8), disc) > 0
        share = float(blind[inside].mean())
        if share <= self.config.max_blind_share:
            return None
        seeable = cv2.morphologyEx((inside & ~blind).astype(np.uint8), cv2.MORPH_OPEN, disc)
        n, lab, stats, _ = cv2.connectedComponentsWithStats(seeable, connectivity=8)
        parts = []
        for k in range(1, n):
            if stats[k, cv2.CC_STAT_AREA] < np.pi * d * d / 4:
                continue  # smaller than the spot: one shot there would burn what it cannot see
            try:  # a pixel of margin: a part that fills the window is no "all foreground" mask
                parts += [r.translated(-1.0, -1.0) for r in regions_from_labels(np.pad(lab == k, 1))]
            except MaskError:
                continue
        return share, parts, (x0, y0)

    def _route_parts(self, rid: int, parts, origin, share: float) -> bool:
        """Make region ``rid``'s path, not begun, again over ``parts`` (regions in window pixels
        from ``origin`` in the current frame) (:meth:`_replan_before`). False where it cannot (the
        paper's law, a region begun, a planning error): the caller leaves the region out instead."""
        # The window's pixels, in the first frame's coordinates the plan is kept in.
        dx, dy = origin[0] - self._plan_shift[0], origin[1] - self._plan_shift[1]
        return self._replan_before(rid, lambda plan0: plan0.with_region_parts(rid, [r.translated(dx, dy) for r in parts]),
                                   f"region {rid}: its path made again over the {len(parts)} part(s) the spot can be "
                                   f"seen on ({100 * (1 - share):.0f} % of it)")

    def _route_past(self, rid: int) -> bool:
        """Take region ``rid``, not begun, out of the path the follower runs: the transit into it,
        its scans and the transit out become one transit routed round the keep-out zone
        (:meth:`Plan.without_region`, :meth:`_replan_before`). Skipped so, the spot travels at
        transit speed on a path that avoids instruments; :meth:`_skip_region`'s jump to the next
        scan pulled it there straight, at the pace of a scan (470 px in 77 s). False where it
        cannot (the paper's law, a region begun, nothing left to treat): the caller skips it as before."""
        return self._replan_before(rid, lambda plan0: plan0.without_region(rid),
                                   f"region {rid} left out of the path: a transit routed past it")

    def _replan_before(self, rid: int, make: Callable[[Plan], Plan], event: str) -> bool:
        """Follow ``make(plan)`` (the plan in the first frame's coordinates, with region ``rid``'s
        path made anew) from now on, the reference sent back to the start of the transit into
        ``rid`` if it had set off along the old one. False where region ``rid`` has begun, the law
        is the paper's (it has no way round), or ``make`` raises :class:`PlanningError`."""
        p = self.path
        own = np.flatnonzero(p.region == rid)
        if self.controller != "follow" or not len(own) or p.sigma >= p.s[own[0]]:
            return False
        try:
            plan0 = make(self._plan0)
        except PlanningError:
            return False
        segs = self._plan0.segments
        into = next(i for i, g in enumerate(segs) if g.region == rid) - 1
        s_start = float(sum(g.length_px for g in segs[:into]))  # arc length where the transit into it began
        self._use_plan0(plan0)
        self._place_reference(min(p.sigma, s_start))
        self.sup.event("replan", event)
        return True

    def _place_reference(self, sigma_px: float) -> None:
        """Put the reference at arc length ``sigma_px`` of the path just taken up (:meth:`_use_plan0`)
        and set its speed profile; the integral starts again, and the distances the runaway test
        kept are dropped (the reference moved to another path, or back along it: no runaway)."""
        self.path.sigma = sigma_px
        self._set_profile()
        self._integral[:] = 0
        self._offs.clear()

    def _skip_region(self, rid: int, reason: str) -> None:
        """Give up on region ``rid``: move the reference to the next region still to treat.

        Not to the skipped region's end: where a region is out of reach, so is its end and the
        start of the transit from it, and the spot would strain after them for good. The spot goes
        straight to the next scan instead (aiming laser only); with nothing left, the procedure ends.
        """
        self.sup.skip(rid, reason)
        p = self.path
        own = np.flatnonzero(p.region == rid)
        self._integral[:] = 0
        self._offs.clear()  # the reference jumps: its distance to the spot is not a runaway
        if not len(own):
            return
        later = np.arange(len(p.s)) > own[-1]
        todo = later & p.scan & (p.region > 0) & ~np.isin(p.region, list(self.sup.skipped))
        nxt = np.flatnonzero(todo)
        if not len(nxt):
            if set(np.unique(p.region[p.scan & (p.region > 0)]).tolist()) <= set(self.sup.skipped):
                # Nothing was treated: that is not a completed procedure, whatever the reasons.
                self.sup.stop(f"every region was skipped (the last: {reason}); nothing was treated")
            else:
                self.sup.event("done", "no region left to treat within reach")
            self.done = True
            return
        if self.controller == "follow":
            p.sigma = max(p.sigma, float(p.s[nxt[0]]))
        else:
            while self._wp < len(self._waypoints) - 1 and self._waypoints[self._wp] < nxt[0]:
                self._wp += 1

    def _ref_index(self) -> int:
        """Index of the path sample the reference is at (the follower's sigma, or the paper's waypoint)."""
        if self.controller == "follow":
            return self.path.index(self.path.sigma)
        return int(self._waypoints[min(self._wp, len(self._waypoints) - 1)])

    # -- faults and re-planning -------------------------------------------------------------
    def _tissue_shift(self, frame: np.ndarray) -> np.ndarray:
        """The tissue's shift for re-planning: the tracker's precise estimate, unless it disagrees
        with the frames' running estimate (a wrong correlation peak), then the running one."""
        coarse = self.monitor.settled_shift()
        fine = self.perception.precise_shift(frame)
        if fine is None:
            return coarse
        return fine if np.hypot(*(fine - coarse)) <= 1.5 else coarse

    def _replan(self, shift: np.ndarray) -> None:
        """The tissue moved rigidly by ``shift`` since the first frame: move what is left of the plan.

        A rigid motion keeps every length and the order of the remaining regions optimal,
        so the re-plan is the original plan translated; progress along it is kept.
        """
        if shift is None or np.hypot(*(shift - self._plan_shift)) <= self.monitor.config.replan_px:
            return
        delta = shift - self._plan_shift
        self._plan_shift = np.asarray(shift, float).copy()
        sigma, speed = self.path.sigma, self.path.speed
        self.plan = self._plan0.translated(*self._plan_shift)
        self.path = PathReference(self.plan)
        self.path.sigma, self.path.speed = sigma, speed  # a translation keeps arc lengths
        self.gate = LaserGate(self.plan.regions, self.plan.spot_diameter_px, self.gate.config, self.plan.no_fire,
                              dt_s=self.dt)
        self._integral[:] = 0
        self.sup.event("replan", f"tissue moved by ({delta[0]:+.1f}, {delta[1]:+.1f}) px; "
                                 f"plan now at ({self._plan_shift[0]:+.1f}, {self._plan_shift[1]:+.1f}) px")

    # -- controllers -----------------------------------------------------------------------
    def _make_waypoints(self) -> np.ndarray:
        p = self.path
        out = [0]
        last = 0.0
        for i in range(1, len(p.pts)):
            kind_change = p.scan[i] != p.scan[i - 1] or p.region[i] != p.region[i - 1]
            if p.scan[i] and p.s[i] - last >= self.config.paper_waypoint_px:
                out.append(i)
                last = p.s[i]
            elif kind_change:
                out.append(i)
                last = p.s[i]
        if out[-1] != len(p.pts) - 1:
            out.append(len(p.pts) - 1)
        return np.array(out)

    def _paper(self, s: np.ndarray, secondary, seen: bool = True) -> tuple[np.ndarray, np.ndarray, int]:
        cfg = self.config
        wp = self._waypoints
        idx = int(wp[min(self._wp, len(wp) - 1)])
        target = self.path.pts[idx]
        if self._t + 1e-9 >= self._next_control:
            self._next_control = self._t + cfg.paper_period_s
            # Coasting blind (the spot under a glint), the waypoints move on for a moment, as the
            # follower's reference does, to bring the spot out; the stretch is then reported
            # untreated (:meth:`_recovered`). The last waypoint counts only on a spot seen there.
            # A spot that has come to rest short of the waypoint (the law's command near it is
            # smaller than what the drive's friction takes) would rest there for good, lasing one
            # spot: after stall_release_s without getting closer, within a waypoint spacing, the
            # waypoint counts as reached (the spot is as close as this drive brings it).
            dist = float(np.hypot(*(s - target)))
            best = self._wp_best
            if best[0] != self._wp or dist < best[1] - 0.05:
                best = (self._wp, dist, self._t)
            self._wp_best = best
            stuck = self._t - best[2] >= cfg.stall_release_s and dist < cfg.paper_waypoint_px
            while not self._freeze and (np.hypot(*(s - target)) < cfg.paper_arrival_px or stuck):
                stuck = False
                if self._wp >= len(wp) - 1:
                    self.done = self.done or seen
                    break
                self._wp += 1
                idx = int(wp[self._wp])
                target = self.path.pts[idx]
            self._hold = self.task.compute(s, target, None, secondary)
            self._last_push = -self.task.error
        self.path.sigma = float(self.path.s[idx])
        # The stretch being driven is the one that leads to the target waypoint.
        return self._hold, target, max(idx - 1, 0) if self._wp > 0 else idx

    def _follow(self, s: np.ndarray, measured: np.ndarray | None, secondary) -> tuple[np.ndarray, np.ndarray, int]:
        cfg, p = self.config, self.path
        ref = p.here
        idx = p.index(p.sigma)
        lag = float(np.hypot(*(ref - s)))
        lo, hi = cfg.scan_lag_px if p.scan[idx] else cfg.transit_lag_px
        share = float(np.clip((hi - lag) / max(hi - lo, 1e-9), 0.0, 1.0))
        if self._freeze:
            share = 0.0  # a fault is active: the reference waits
        elif self._dwell > 0:
            share = 0.0  # on a single shot: the reference holds while the laser fires
            if lag <= lo:
                self._dwell -= 1
        elif self._refused and p.scan[idx]:
            share = 0.0  # the gate refused the last frame: wait for the spot rather than scan unlased
        held = self.sup.timer("held", share == 0.0 and not self._freeze and self._dwell == 0, self.dt)
        if held >= cfg.stall_release_s and measured is not None and np.hypot(*(ref - measured)) <= lo:
            # Commands chattering inside a drive's play can swing the prediction around a spot that
            # sits on the reference; waiting for the prediction would hold it for good.
            share = 1.0
            self._integral[:] = 0
        v_ff = p.velocity(share)
        extra = np.clip(self._ki * self._integral, -cfg.integral_px_s, cfg.integral_px_s)
        v = self.task.compute(s, ref, v_ff, secondary, extra_px_s=extra)
        self._last_push = v_ff - self.task.gain * self.task.error + extra
        self._integral = self._integral + (ref - s) * self.dt
        _, on_shot = p.advance(self.dt, share)
        if on_shot:
            self._dwell = max(1, int(round(cfg.dwell_s / self.dt)))
        if p.done and lag < cfg.paper_arrival_px and measured is not None:
            self.done = True  # only on a spot seen at the end, never on one coasted blind
        return v, ref, idx

    # -- output ----------------------------------------------------------------------------
    def _emit(self, v, phase, meas, desired, region, laser) -> Command:
        v = np.asarray(v, float).copy()
        self.model.push(v)  # the drive model runs what is sent; it predicts what the outputs do
        self._sent = v
        t = self._t
        self._t += self.dt
        faults = tuple(sorted(self.monitor.active()))
        self.sup.t_s = t
        self.sup.faults(frozenset(faults))
        self._settle_correction(set(faults))
        power = self._power if laser == "surgical" else 0.0
        self._power = 1.0
        return Command(v, laser, self.done, phase, None if desired is None else (float(desired[0]), float(desired[1])),
                       None if meas is None else (float(meas[0]), float(meas[1])), region, faults, t, power)
