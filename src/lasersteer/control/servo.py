"""Image-based visual servoing of the laser spot along a plan (paper §III), and a better law.

The feature is the spot's image position s (pixels). Its velocity relates to the
actuator rates by the image Jacobian J = L_s K (2 x n): eq. 9-11 of the paper
combine the interaction matrix of a point with the eye-to-hand twist transform
and the robot Jacobian, which for a spot on a fixed surface is exactly this 2 x n
map. The controllers compute an image-space velocity and map it to actuator
rates with a (weighted) Moore-Penrose pseudo-inverse; a secondary task (e.g.
"keep the arm still") runs in the null space, as ViSP's ``vpServo::secondaryTask``.

Controllers
-----------
``paper``   The paper's waypoint regulation: v = -lambda J^+ (s - s*), at its 100 ms
            iteration, s* advancing to the next waypoint of the path once the error is
            under 1 px (§IV).
``follow``  Path following with the velocity profile decoupled from the geometry
            (after Seon, Tamadazte & Andreff, T-RO 2015): a reference point moves along
            the path at a speed set by the segment kind and the path's curvature, and
            waits while the spot lags; the command is the reference's velocity fed
            forward plus PI feedback, every frame, with a one-frame latency predictor.

The Jacobian is either given (a matrix, or a callable returning the current one:
the model of a calibrated robot) or estimated without a model: a short
identification motion of each actuator at start-up, then Broyden updates online.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..errors import PlanningError
from ..geometry import resample_polyline
from ..planning.plan import Plan
from ..vision.detect import DetectorConfig, find_spot
from ..vision.track import check_frame
from .gate import GateConfig, LaserGate
from .monitor import FaultMonitor, MonitorConfig

#: Faults that make the image untrustworthy or the plan stale: the actuators hold still.
PAUSING_FAULTS = frozenset({"no-frame", "stale-frame", "occlusion", "glare", "tissue-moving"})

__all__ = ["ControlConfig", "Command", "LaserSteering", "CONTROLLERS"]

CONTROLLERS = ("paper", "follow")


@dataclass(frozen=True)
class ControlConfig:
    """Controller parameters (pixels, seconds, actuator units).

    paper_*: the paper's law; follow_*: the path follower; id_*: model-free start-up.
    broyden_gain, broyden_min_px: the online Jacobian update, learnt only from frames whose
    predicted spot motion is at least ``broyden_min_px``: on the slowest motions the wires'
    play and friction corrupt the secant (play fully compensated, seeds 100-105: 18.6 µm
    with 0.5 px, 17.0 µm with 1 px; seeds 200-209: 16.8 µm with 1 px, 19.1 µm with 3 px,
    transits only).
    backlash, stiction: per-actuator play (full width) and Coulomb rate loss, when known
    from calibration; the follower then pre-compensates them (inverse backlash model).
    backlash_share: how much of that play the compensation takes up (estimated Jacobian,
    seeds 200-209: 0.7 -> 22.0 µm, 103 s; 1.0 -> 16.8 µm, 91 s; seeds 100-105 with the
    earlier curve limit: 1.15 -> 30.4 µm, the over-compensation's limit cycle).
    follow_min_speed_px_s: the curve limit never slows the reference below this (a guard: a
    reference that stops with the surgical laser on burns one spot).
    follow_stall_frames: after this many frames of waiting with no fault, a measured spot within
    ``follow_max_lag_px`` of the reference releases it, whatever the latency predictor says.
    follow_lateral_accel_px_s2: the reference slows in curves to keep speed^2 * curvature
    under this; the spot otherwise cuts the outer pass's tight bends, missing outline pixels
    on one side and lasing healthy ones on the other (seeds 200-209, estimated Jacobian:
    400 -> cover 99.50 %, collateral 1.58 %, 89 s; 150 -> 99.57 %, 0.91 %, 91 s;
    100 -> 99.63 %, 0.75 %, 95 s).
    estimate_backlash: with the Jacobian estimated and no calibrated backlash, use the play
    the start-up identification measured.
    track_every_frames: one region's CSRT tracker is updated every this many frames (a CSRT
    update costs 14-25 ms; every other one goes to the region being treated).
    shift_every_frames: the tissue's global shift (which moves all regions, and says when the
    tissue moves) is measured every this many frames (~0.5 ms each).
    """

    controller: str = "follow"
    paper_gain: float = 6.0
    paper_period_s: float = 0.1
    paper_arrival_px: float = 1.0
    paper_waypoint_px: float = 2.5
    follow_scan_speed_px_s: float = 32.0
    follow_transit_speed_px_s: float = 150.0
    follow_lateral_accel_px_s2: float = 150.0
    follow_min_speed_px_s: float = 4.0
    follow_kp: float = 20.0
    follow_ki: float = 15.0
    follow_max_lag_px: float = 0.8
    follow_stall_frames: int = 25
    follow_dwell_frames: int = 2
    gate_window_px: float = 6.0
    lost_coast_frames: int = 75
    lost_advance_frames: int = 40
    reidentify_px: float = 25.0
    backlash_share: float = 1.0
    latency_frames: int = 1
    damping: float = 1e-6
    id_start_step: float = 5e-4
    id_target_px: float = 4.0
    id_max_step: float = 0.05
    broyden_gain: float = 0.02
    broyden_min_px: float = 1.0
    max_rate: float = 1.0
    backlash: tuple[float, ...] | None = None
    stiction: tuple[float, ...] | None = None
    track_every_frames: int = 100
    estimate_backlash: bool = True
    shift_every_frames: int = 2


@dataclass(frozen=True)
class Command:
    """What to do this frame.

    velocity: actuator rates (n_actuators,); laser: 'off' | 'aim' | 'surgical';
    done: the path is complete, or the procedure stopped; phase: 'identify' | 'transit' |
    'scan' | 'lost' | 'paused' | 'done' | 'stopped';
    desired_px / measured_px: reference and measured spot (x, y) or None; region: id or None;
    faults: the monitor's active faults this frame.
    """

    velocity: np.ndarray
    laser: str
    done: bool
    phase: str
    desired_px: tuple[float, float] | None
    measured_px: tuple[float, float] | None
    region: int | None
    faults: tuple[str, ...] = ()


class _Path:
    """The plan's path, densely sampled, with segment kind and region per sample."""

    def __init__(self, plan: Plan, step_px: float = 0.5):
        pts, scan, region, shot = [], [], [], []
        for seg in plan.segments:
            dense = resample_polyline(seg.points, step_px) if len(seg.points) > 1 else seg.points
            is_shot = seg.kind == "scan" and len(seg.points) == 1
            if pts and not is_shot:
                dense = dense[1:] if len(dense) > 1 and np.allclose(pts[-1][-1], dense[0]) else dense
            if len(dense) == 0:
                continue
            pts.append(dense)
            scan.append(np.full(len(dense), seg.kind == "scan"))
            region.append(np.full(len(dense), -1 if seg.region is None else seg.region))
            shot.append(np.full(len(dense), is_shot))
        if not pts:
            raise PlanningError("the plan has no path to follow")
        self.pts = np.vstack(pts)
        self.scan = np.concatenate(scan)
        self.region = np.concatenate(region)
        seg = np.hypot(*np.diff(self.pts, axis=0).T)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self.length = float(self.s[-1])
        tang = np.gradient(self.pts, axis=0)
        norm = np.hypot(tang[:, 0], tang[:, 1])
        self.tangent = tang / np.maximum(norm, 1e-12)[:, None]
        # Curvature from the turning of the tangent per unit length, smoothed over ~2 px.
        ang = np.unwrap(np.arctan2(self.tangent[:, 1], self.tangent[:, 0]))
        # A repeated point (a pass that ends where a shot sits) has no length: floored at half
        # a sample, it reads as the sharp corner it is, not as an infinite curvature that
        # would stop the reference for good (seed 202 dwelt 511 s there with the laser on).
        ds = np.maximum(np.gradient(self.s), 0.5 * step_px)
        kappa = np.abs(np.gradient(ang) / ds)
        k = 5
        self.kappa = np.convolve(kappa, np.ones(k) / k, mode="same")
        # Single-point scans (one shot) have no length: the follower dwells on them.
        self.shot_s = self.s[np.concatenate(shot)]

    def nearest(self, xy: np.ndarray, s_lo: float, s_hi: float) -> tuple[np.ndarray, int]:
        """Closest path sample to ``xy`` with arc length in [s_lo, s_hi]: (point, index)."""
        a, b = self.index(s_lo), self.index(s_hi) + 1
        d = np.hypot(*(self.pts[a:b] - xy).T)
        j = a + int(np.argmin(d))
        return self.pts[j], j

    def index(self, sigma: float) -> int:
        return int(min(len(self.s) - 1, max(0, np.searchsorted(self.s, sigma, side="right") - 1)))

    def point(self, sigma: float) -> np.ndarray:
        i = self.index(sigma)
        if i >= len(self.s) - 1:
            return self.pts[-1]
        t = (sigma - self.s[i]) / max(self.s[i + 1] - self.s[i], 1e-12)
        return self.pts[i] + t * (self.pts[i + 1] - self.pts[i])


def _wpinv(J: np.ndarray, weights: np.ndarray, damping: float) -> np.ndarray:
    Wi = np.diag(1.0 / weights)
    A = J @ Wi @ J.T + damping * np.eye(J.shape[0])
    return Wi @ J.T @ np.linalg.inv(A)


class LaserSteering:
    """Steer the laser spot along ``plan`` from camera frames.

    Args:
        plan: the scan plan (image pixels).
        dt: frame period, seconds.
        n_actuators: number of actuators the velocities are for.
        jacobian: (2, n) image Jacobian, a callable returning it, or None to estimate it.
        controller: 'follow' (default) or 'paper'.
        weights: cost of each actuator's motion in the weighted pseudo-inverse (default 1).
        config, gate, detector, monitor: parameters.
        tracking: track the tissue and the regions (:class:`lasersteer.vision.Tracker`): the plan
            follows the tissue when it moves, and a region whose tracker is lost is not lased.
            The first frame given to :meth:`step` is the plan's reference.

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
                 tracking: bool = True):
        controller = controller or config.controller
        if controller not in CONTROLLERS:
            raise PlanningError(f"unknown controller {controller!r}; choose one of: {', '.join(CONTROLLERS)}")
        if not dt > 0:
            raise PlanningError(f"dt must be a positive frame period in seconds, got {dt}")
        self.plan = plan
        self.dt = float(dt)
        self.n = int(n_actuators)
        self.controller = controller
        self.config = config
        self.detector = detector
        self.weights = np.ones(self.n) if weights is None else np.asarray(weights, float)
        self.gate = LaserGate(plan.regions, plan.spot_diameter_px, gate, plan.no_fire)
        self.monitor = FaultMonitor(monitor)
        self.tracking = bool(tracking)
        self._tracker = None
        self._plan0 = plan
        self._plan_shift = np.zeros(2)
        self._drift_checked = np.zeros(2)
        self._freeze = False
        self._paused = 0
        self._actuation = 0
        self._region_wait = 0
        self._skipped: set[int] = set()
        self._faults_before: set[str] = set()
        self._events: list[dict] = []
        self.stop_reason: str | None = None
        self.path = _Path(plan)
        self._jac_source = jacobian
        self._J = None if jacobian is None or callable(jacobian) else np.asarray(jacobian, float)
        self.estimating = jacobian is None
        self._id = _Identification(self.n, config, self.dt) if self.estimating else None
        self._sigma = 0.0
        self._dwell = 0
        self._held = 0  # frames the follower's reference has waited with no fault
        self._integral = np.zeros(2)
        self._history: list[np.ndarray] = []  # commanded rates, newest last
        self._last_meas: np.ndarray | None = None
        self._last_valid: np.ndarray | None = None
        self._hold = np.zeros(self.n)
        self._t = 0.0
        self._next_control = 0.0
        self._waypoints = self._make_waypoints() if controller == "paper" else None
        # Inverse backlash: the controller's own model of each wire's motor and tip positions.
        self._motor_hat = np.zeros(self.n)
        self._tip_hat = np.zeros(self.n)
        self._side = np.zeros(self.n)
        self._effective: np.ndarray | None = None
        self._lost = 0
        self._dead_reckoned: np.ndarray | None = None
        self._wp = 0
        self.done = False

    # -- public ----------------------------------------------------------------------------
    @property
    def jacobian(self) -> np.ndarray | None:
        """The image Jacobian in use (estimated or given), (2, n)."""
        if callable(self._jac_source):
            return np.asarray(self._jac_source(), float)
        return self._J

    def step(self, frame: np.ndarray | None, secondary: np.ndarray | None = None,
             stamp_s: float | None = None) -> Command:
        """Measure the spot in ``frame`` and return this frame's command.

        ``frame`` None: no image arrived this period. ``stamp_s``: the frame's capture
        time on this controller's clock (``step`` k runs at k * dt), if the camera stamps
        frames; a frame older than the known latency is then not trusted.
        """
        mon = self.monitor
        mon.tick()
        cfg = self.config
        meas, conf, shift = None, 0.0, None
        lost_regions: set[int] = set()
        if frame is None:
            mon.raise_fault("no-frame", 0)
        else:
            check_frame(frame)
            if stamp_s is not None and self._t - float(stamp_s) > \
                    (cfg.latency_frames + mon.config.stale_frames) * self.dt + 1e-9:
                mon.raise_fault("stale-frame", 0)
            mon.image(frame)
            trusted = not (mon.active() & {"stale-frame", "occlusion", "glare"})
            if trusted:
                meas, conf, shift, lost_regions = self._measure(frame)
                if mon.tissue(shift):
                    self._replan(self._tissue_shift(frame))
                elif shift is not None and not (mon.active() & {"tissue-moving"}) and \
                        np.hypot(*(mon.settled_shift() - self._plan_shift)) > 1.0 and \
                        np.hypot(*(mon.settled_shift() - self._drift_checked)) > 0.5:
                    # A slow drift, never fast enough to be seen moving (checked once per half
                    # pixel of the running estimate: it can be a pixel off where the precise one is not).
                    self._drift_checked = mon.settled_shift()
                    self._replan(self._tissue_shift(frame))
        if self.estimating and not self._id.finished:
            v = self._id.step(meas if not mon.active() else None)
            if self._id.finished:
                self._J = self._id.J
            return self._emit(v, "identify", meas, None, None, "aim")
        if self.done:
            return self._emit(np.zeros(self.n), "stopped" if self.stop_reason else "done", meas, None, None, "off")
        J = self.jacobian
        pause = mon.active() & PAUSING_FAULTS
        if pause:
            # The image cannot be trusted (or the tissue moves under the plan): hold still, aim only.
            self._paused += 1
            self._integral[:] = 0
            self._last_meas = None
            mon.motion(None, None)
            if self._paused * self.dt > mon.config.pause_stop_s:
                self._stop(f"paused for {self._paused * self.dt:.1f} s ({', '.join(sorted(pause))})")
                return self._emit(np.zeros(self.n), "stopped", meas, None, None, "off")
            return self._emit(np.zeros(self.n), "paused", meas, None, None, "aim")
        self._paused = 0
        moved = None if meas is None or self._last_meas is None else meas - self._last_meas
        inc = self._predicted_motion(J, 1, lag=cfg.latency_frames) if meas is not None else None
        mon.motion(meas, inc)
        if self.estimating and moved is not None and not mon.jumped:
            self._broyden(moved)
        self._last_meas = meas
        if meas is not None:
            self._last_valid = meas
        if meas is None:
            # Lost (a glint can swallow the spot): coast on the model for a while, aiming laser
            # only, so that the spot comes out of the glint; then hold still and wait.
            self._lost += 1
            mon.raise_fault("spot-lost")
            self._integral[:] = 0
            if self._lost * self.dt > mon.config.lost_stop_s:
                self._stop(f"laser spot not seen for {self._lost * self.dt:.1f} s (out of view or hidden)")
                return self._emit(np.zeros(self.n), "stopped", None, None, None, "off")
            if self._dead_reckoned is None or self._lost > cfg.lost_coast_frames:
                return self._emit(np.zeros(self.n), "lost", None, None, None, "aim")
            self._dead_reckoned = self._dead_reckoned + self._predicted_motion(J, 1)
            # The reference moves on for a moment, which takes the spot out of a glint that hid
            # it; then it waits (a spot knocked out of view must not skip the path).
            self._freeze = self._lost > cfg.lost_advance_frames
            v, desired, _ = (self._paper if self.controller == "paper" else self._follow)(
                self._dead_reckoned, J, secondary)
            return self._emit(v, "lost", None, desired, None, "aim")
        self._lost = 0
        faults = mon.active()
        current = self.current_region()
        if current is not None and current in lost_regions:
            mon.raise_fault("region-lost", 0)
            self._region_wait += 1
            if self._region_wait * self.dt > mon.config.region_wait_s:
                self._skip_region(current)
            faults = mon.active()
        else:
            self._region_wait = 0
        if "actuation" in faults:
            self._actuation += 1
            if self._actuation * self.dt > mon.config.actuation_stop_s:
                self._stop(f"the spot has not followed the commands for {self._actuation * self.dt:.1f} s "
                           "(a stalled motor or a slipping wire)")
                return self._emit(np.zeros(self.n), "stopped", meas, None, None, "off")
        else:
            self._actuation = 0
        # While any fault is active the reference waits: nothing is skipped, only delayed.
        self._freeze = bool(faults)
        pred = meas + self._predicted_motion(J)
        self._dead_reckoned = pred
        if self.controller == "paper":
            # The paper's law regulates the measured spot itself: no latency predictor.
            v, desired, idx = self._paper(meas, J, secondary)
        else:
            v, desired, idx = self._follow(pred, J, secondary, measured=meas)
        if self.estimating and np.hypot(*(meas - desired)) > cfg.reidentify_px:
            # The estimate has gone wrong (the spot runs away): identify again, from here.
            self._id = _Identification(self.n, cfg, self.dt)
            self._integral[:] = 0
            self._event("reidentify", f"spot {np.hypot(*(meas - desired)):.0f} px from the path")
            return self._emit(np.zeros(self.n), "identify", meas, None, None, "aim")
        on_scan = bool(self.path.scan[idx])
        region = int(self.path.region[idx]) if self.path.region[idx] > 0 else None
        # The gate asks whether the measured spot is on the path, near where the reference is
        # (the measurement is a frame old, the reference has moved on: not whether it is on it).
        s_ref = float(self.path.s[idx])
        on_path, j = self.path.nearest(meas, s_ref - cfg.gate_window_px, s_ref + 0.5)
        if not (self.path.scan[j] and self.path.region[j] == self.path.region[idx]):
            on_scan = on_scan and bool(self.path.scan[j])
        fault = bool(faults) or (region is not None and region in lost_regions)
        laser = self.gate.decide("surgical" if on_scan else "aim", region, tuple(meas), conf, on_path,
                                 fault=fault, done=self.done, predicted_xy=tuple(pred + J @ v * self.dt),
                                 step_px=None if moved is None else float(np.hypot(*(moved - inc))))
        phase = "done" if self.done else ("paused" if faults else ("scan" if on_scan else "transit"))
        return self._emit(v, phase, meas, desired, region, laser)

    def report(self) -> dict:
        """What happened: completed or why stopped, progress, untreated regions, fault events."""
        s_now = float(self.path.s[self._ref_index()])
        untreated = set(self._skipped)
        if self.stop_reason:
            for rid in {int(r) for r in self.path.region[self.path.s > s_now + 1e-6] if r > 0}:
                if self.path.scan[(self.path.region == rid)].any():
                    untreated.add(rid)
        return {"completed": bool(self.done and self.stop_reason is None), "stop_reason": self.stop_reason,
                "progress": self.progress, "untreated_regions": sorted(untreated),
                "skipped_regions": sorted(self._skipped), "events": list(self._events),
                "identified_backlash": None if self._id is None or not self._id.finished
                else [float(b) for b in self._id.backlash]}

    @property
    def tracker(self):
        """The region and tissue tracker (None before the first frame, or when tracking is off)."""
        return self._tracker

    # -- faults and re-planning -------------------------------------------------------------
    def _measure(self, frame: np.ndarray):
        """Spot (x, y) or None, its score, the tissue shift, and the ids of lost region trackers."""
        if self.tracking:
            if self._tracker is None:
                from ..vision.track import Tracker

                self._tracker = Tracker(frame, list(self._plan0.regions), spot_diameter_px=self.plan.spot_diameter_px,
                                        region_every=self.config.track_every_frames,
                                        shift_every=self.config.shift_every_frames, config=self.detector)
            st = self._tracker.update(frame, focus=self.current_region())
            meas = None if st.spot is None else np.array(st.spot)
            return meas, st.spot_confidence, st.shift_px, {r.id for r in st.regions if r.lost}
        near = self._last_valid
        m = find_spot(frame, near, self.plan.spot_diameter_px, self.detector) if near is not None else None
        if m is None:
            m = find_spot(frame, None, self.plan.spot_diameter_px, self.detector)
        return (None, 0.0, None, set()) if m is None else (np.array(m.xy), m.score, None, set())

    def _tissue_shift(self, frame: np.ndarray) -> np.ndarray:
        """The tissue's shift for re-planning: the tracker's precise estimate, unless it disagrees
        with the frames' running estimate (a wrong correlation peak), then the running one."""
        coarse = self.monitor.settled_shift()
        fine = self._tracker.precise_shift(frame)
        return fine if np.hypot(*(fine - coarse)) <= 1.5 else coarse

    def _replan(self, shift: np.ndarray) -> None:
        """The tissue moved rigidly by ``shift`` since the first frame: move what is left of the plan.

        A rigid motion keeps every length and the order of the remaining regions optimal,
        so the re-plan is the original plan translated; progress along it is kept.
        """
        if np.hypot(*(shift - self._plan_shift)) <= self.monitor.config.replan_px:
            return
        delta = shift - self._plan_shift
        self._plan_shift = np.asarray(shift, float).copy()
        self.plan = self._plan0.translated(*self._plan_shift)
        self.path = _Path(self.plan)
        self.gate = LaserGate(self.plan.regions, self.plan.spot_diameter_px, self.gate.config, self.plan.no_fire)
        self._integral[:] = 0
        self._event("replan", f"tissue moved by ({delta[0]:+.1f}, {delta[1]:+.1f}) px; "
                              f"plan now at ({self._plan_shift[0]:+.1f}, {self._plan_shift[1]:+.1f}) px")

    @property
    def progress(self) -> float:
        """Share of the path done, 0-1."""
        if self.controller == "follow":
            return float(min(1.0, self._sigma / max(self.path.length, 1e-9)))
        return float(min(1.0, self._wp / max(len(self._waypoints) - 1, 1)))

    def _ref_index(self) -> int:
        """Index of the path sample the reference is at (the follower's sigma, or the paper's waypoint)."""
        if self.controller == "follow":
            return self.path.index(self._sigma)
        return int(self._waypoints[min(self._wp, len(self._waypoints) - 1)])

    def current_region(self) -> int | None:
        """The id of the region the reference is in now (None on an inter-region transit)."""
        r = int(self.path.region[self._ref_index()])
        return r if r > 0 else None

    def next_region(self) -> int | None:
        """The id of the next region the path treats from here (None when none is left)."""
        ahead = self.path.region[self._ref_index():]
        ahead = ahead[ahead > 0]
        return int(ahead[0]) if len(ahead) else None

    def _skip_region(self, rid: int) -> None:
        """Give up on region ``rid`` (its tracker stayed lost): jump the reference past it."""
        after = np.flatnonzero(self.path.region == rid)
        s_end = float(self.path.s[after[-1]])
        if self.controller == "follow":
            self._sigma = max(self._sigma, s_end)
        else:
            while self._wp < len(self._waypoints) - 1 and self._waypoints[self._wp] <= after[-1]:
                self._wp += 1
        self._skipped.add(rid)
        self._region_wait = 0
        self._event("skip-region", f"region {rid}: tracker lost for {self.monitor.config.region_wait_s:.0f} s; "
                                   "left untreated")

    def _stop(self, reason: str) -> None:
        self.done = True
        self.stop_reason = reason
        self._event("stop", reason)

    def _event(self, kind: str, detail: str) -> None:
        self._events.append({"t_s": round(self._t, 4), "event": kind, "detail": detail})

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

    def _paper(self, s: np.ndarray, J: np.ndarray, secondary) -> tuple[np.ndarray, np.ndarray, int]:
        cfg = self.config
        wp = self._waypoints
        idx = int(wp[min(self._wp, len(wp) - 1)])
        target = self.path.pts[idx]
        if self._t + 1e-9 >= self._next_control:
            self._next_control = self._t + cfg.paper_period_s
            while not self._freeze and np.hypot(*(s - target)) < cfg.paper_arrival_px:
                if self._wp >= len(wp) - 1:
                    self.done = True
                    break
                self._wp += 1
                idx = int(wp[self._wp])
                target = self.path.pts[idx]
            e = s - target
            v_img = -cfg.paper_gain * e
            self._hold = self._to_joints(v_img, J, secondary)
        # The stretch being driven is the one that leads to the target waypoint.
        return self._hold, target, max(idx - 1, 0) if self._wp > 0 else idx

    def _follow(self, s: np.ndarray, J: np.ndarray, secondary,
                measured: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int]:
        cfg, p = self.config, self.path
        ref = p.point(self._sigma)
        err = ref - s
        idx = p.index(self._sigma)
        sigma0 = self._sigma
        # Watchdog: commands chattering inside the wires' play move the predicted spot back and
        # forth by a pixel while the spot itself stays put on the reference; waiting for the
        # prediction would hold the reference for good (seed 101, estimated Jacobian: 880 s).
        # After a second of waiting, a measured spot on the reference lets it go on.
        stalled = (self._held >= cfg.follow_stall_frames and measured is not None
                   and np.hypot(*(ref - measured)) <= cfg.follow_max_lag_px)
        if stalled:
            self._integral[:] = 0
            err = np.zeros(2)
        if self._freeze:
            speed = 0.0  # a fault is active: the reference waits
        elif self._dwell > 0:
            # On a single shot: hold the reference there while the laser fires.
            speed = 0.0
            if np.hypot(*err) <= cfg.follow_max_lag_px:
                self._dwell -= 1
        elif np.hypot(*err) <= cfg.follow_max_lag_px:
            speed = cfg.follow_scan_speed_px_s if p.scan[idx] else cfg.follow_transit_speed_px_s
            speed = min(speed, max(np.sqrt(cfg.follow_lateral_accel_px_s2 / max(p.kappa[idx], 1e-6)),
                                   cfg.follow_min_speed_px_s))
            new_sigma = min(p.length, self._sigma + speed * self.dt)
            ahead = p.shot_s[(p.shot_s > self._sigma + 1e-9) & (p.shot_s <= new_sigma + 1e-9)]
            if len(ahead):
                new_sigma = float(ahead[0])
                self._dwell = cfg.follow_dwell_frames
                speed = 0.0
            self._sigma = new_sigma
        else:
            speed = 0.0
        self._held = 0 if (self._freeze or self._sigma > sigma0 or self._dwell > 0) else self._held + 1
        idx = p.index(self._sigma)
        ref = p.point(self._sigma)
        err = ref - s
        if self._sigma >= p.length and np.hypot(*err) < cfg.paper_arrival_px:
            self.done = True
        self._integral = np.clip(self._integral + err * self.dt, -2.0, 2.0)
        v_img = speed * p.tangent[idx] + cfg.follow_kp * err + cfg.follow_ki * self._integral
        v = self._to_joints(v_img, J, secondary)
        self._effective = v  # what the tip is expected to do: the predictor's input
        return self._compensate(v), ref, idx

    def _compensate(self, v: np.ndarray) -> np.ndarray:
        """Add the motor motion that takes up backlash and friction before the tip can move."""
        cfg = self.config
        if cfg.backlash is None and cfg.stiction is None and not (self.estimating and cfg.estimate_backlash):
            return v
        b = np.asarray(cfg.backlash, float) if cfg.backlash is not None else \
            (self._id.backlash if self._id is not None and self._id.finished and cfg.estimate_backlash
             else np.zeros(self.n))
        f = np.zeros(self.n) if cfg.stiction is None else np.asarray(cfg.stiction, float)
        # Take up the play, no more: over-compensating a reversal makes the next correction
        # reverse again, a limit cycle (share 1.15 costs 9 µm); under-compensating it leaves
        # lost motion at every reversal (share 0.7 costs 5 µm and 12 s, seeds 200-209).
        half = cfg.backlash_share * b / 2
        gap = self._motor_hat - self._tip_hat  # in [-half, half]
        # Reverse the play only for a deliberate reversal, not for feedback chatter around zero.
        decided = np.abs(v) > np.maximum(2 * f, 2e-3)
        self._side = np.where(decided, np.sign(v), self._side)
        want = self._side * half  # where the play must sit for the tip to follow
        out = v + (want - gap) / self.dt
        out = out + np.sign(out) * f
        # Track the model: motor moves by the command net of friction, tip follows out of the play.
        net = np.sign(out) * np.maximum(np.abs(out) - f, 0.0)
        self._motor_hat = self._motor_hat + net * self.dt
        self._tip_hat = np.where(self._motor_hat - self._tip_hat > half, self._motor_hat - half, self._tip_hat)
        self._tip_hat = np.where(self._motor_hat - self._tip_hat < -half, self._motor_hat + half, self._tip_hat)
        return out

    # -- helpers ---------------------------------------------------------------------------
    def _to_joints(self, v_img: np.ndarray, J: np.ndarray, secondary) -> np.ndarray:
        Jp = _wpinv(J, self.weights, self.config.damping)
        v = Jp @ v_img
        if secondary is not None:
            v = v + (np.eye(self.n) - Jp @ J) @ np.asarray(secondary, float)
        peak = np.abs(v).max()
        if peak > self.config.max_rate:
            v = v * (self.config.max_rate / peak)
        return v

    def _predicted_motion(self, J: np.ndarray, frames: int | None = None, lag: int = 0) -> np.ndarray:
        """Image motion commanded in the frames the measurement has not seen yet (latency);
        with ``lag``, the ``frames`` commands before the newest ``lag`` ones."""
        k = self.config.latency_frames if frames is None else frames
        if k <= 0 or len(self._history) < k + lag:
            return np.zeros(2)
        recent = self._history[len(self._history) - lag - k: len(self._history) - lag]
        return J @ (np.sum(recent, axis=0) * self.dt)

    def _broyden(self, ds: np.ndarray) -> None:
        k = self.config.latency_frames
        if len(self._history) <= k:
            return
        dq = self._history[-1 - k] * self.dt
        # Only the actuators that really moved are learnt from: a stiff arm joint nudged by the
        # null-space task would otherwise soak up the wires' backlash as a wrong column.
        moved = np.abs(dq) >= 0.3 * np.abs(dq).max() if np.abs(dq).max() > 0 else np.zeros(self.n, bool)
        dq = np.where(moved, dq, 0.0)
        nq = float(dq @ dq)
        pred = self._J @ dq
        # Steps lost in the noise, or jumps (a glint, a re-detection), teach nothing.
        if nq < 1e-12 or np.hypot(*pred) < self.config.broyden_min_px or np.hypot(*ds) > 20:
            return
        self._J = self._J + self.config.broyden_gain * np.outer(ds - pred, dq) / nq

    def _emit(self, v, phase, meas, desired, region, laser) -> Command:
        v = np.asarray(v, float).copy()
        # The predictor and the Jacobian update need the motion the tip makes, not the extra
        # motor motion that only takes up the wires' play.
        eff = self._effective if self._effective is not None else v
        self._effective = None
        self._history.append(np.asarray(eff, float).copy())
        if len(self._history) > 8:
            self._history.pop(0)
        self._t += self.dt
        faults = tuple(sorted(self.monitor.active()))
        self._track_fault_events(faults)
        return Command(v, laser, self.done, phase, None if desired is None else (float(desired[0]), float(desired[1])),
                       None if meas is None else (float(meas[0]), float(meas[1])), region, faults)

    def _track_fault_events(self, faults: tuple[str, ...]) -> None:
        now = set(faults)
        for f in sorted(now - self._faults_before):
            self._events.append({"t_s": round(self._t - self.dt, 4), "event": "fault", "detail": f})
        for f in sorted(self._faults_before - now):
            self._events.append({"t_s": round(self._t - self.dt, 4), "event": "cleared", "detail": f})
        self._faults_before = now


@dataclass
class _Identification:
    """Start-up identification: move each actuator alone and watch the spot.

    Per actuator: a step forward that only takes up any play, a measured step
    forward, a step back that takes up the play the other way, a measured step
    back; the column of J is the mean measured displacement over the step size.
    The step grows until the spot moves ``id_target_px``, so the same schedule
    works for a stiff arm joint and for a wire-driven bend. The first step back
    also measures the play: it moves the spot less than the second by the play
    it takes up, so play = step (1 - |first| / |second|) (``backlash``).
    """

    n: int
    config: ControlConfig
    dt: float
    J: np.ndarray = field(init=False)
    finished: bool = field(default=False, init=False)

    def __post_init__(self):
        self.J = np.zeros((2, self.n))
        self._i = 0
        self._step = np.full(self.n, self.config.id_start_step)
        wait = ["wait"] * (self.config.latency_frames + 1)
        self._plan = (["move+"] + wait + ["mark"] + ["move+"] + wait + ["read+"] +
                      ["move-"] + wait + ["mark"] + ["move-"] + wait + ["read-"])
        self._phase = 0
        self._ref = None
        self._disp: list[np.ndarray] = []
        self._after_plus: np.ndarray | None = None
        self.backlash = np.zeros(self.n)

    def step(self, meas) -> np.ndarray:
        v = np.zeros(self.n)
        if meas is None:
            return v  # wait for the spot
        action = self._plan[self._phase]
        if action == "move+":
            v[self._i] = self._step[self._i]
        elif action == "move-":
            v[self._i] = -self._step[self._i]
        elif action == "mark":
            if self._after_plus is not None:
                self._disp.append(meas - self._after_plus)  # the step back that took up the play
            self._ref = meas.copy()
        elif action == "read+":
            self._disp = [meas - self._ref]
            self._after_plus = meas.copy()
        elif action == "read-":
            d = 0.5 * (self._disp[0] + (self._ref - meas))
            if np.hypot(*d) < self.config.id_target_px and self._step[self._i] < self.config.id_max_step:
                self._step[self._i] = min(self.config.id_max_step, self._step[self._i] * 3)
            else:
                self.J[:, self._i] = d / self._step[self._i]
                full = float(np.hypot(*(self._ref - meas)))
                share = 1.0 - float(np.hypot(*self._disp[1])) / max(full, 1e-9)
                # Below 15 % of the step the difference is measurement noise, not play.
                self.backlash[self._i] = self._step[self._i] * share if full >= 1.0 and share > 0.15 else 0.0
                self._i += 1
                if self._i >= self.n:
                    self.finished = True
            self._after_plus = None
            self._phase = -1
        self._phase += 1
        return v / self.dt  # the step is made within one frame
