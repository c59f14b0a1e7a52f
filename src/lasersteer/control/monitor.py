"""Fault detection for the steering loop: what the images say about the camera, the tissue and the wires.

The controller is never told that something went wrong; it has to see it. Each
frame the monitor looks at what arrived and raises named faults:

``no-frame``         no image arrived this period;
``stale-frame``      the image is older than the camera's known latency (its capture stamp says so);
``occlusion``        the view lost most of its contrast (smoke, a lens in fog);
``glare``            far more of the view is saturated than at the start (a burst of reflections);
``tissue-moving``    the tissue moves in the image (phase correlation of quarter-size frames);
``actuation``        the spot does not move as commanded over the last frames (a stalled motor, a
                     slipping wire): measured and expected image motion disagree. Beside it,
                     an account of the commanded motion the spot has not shown since it last
                     followed (:attr:`FaultMonitor.unexplained_px`), which does not lapse as the
                     fault's hold does: the steering holds the drive still beyond its bound;
``spot-lost``        the laser spot is not found for longer than a glint can hide it (out of view),
                     and no glint lies where the model puts it (a glint streak along the path hides
                     the spot for as long as it takes to cross it: not a fault);
``region-lost``      the tracker of the region being treated reports failure;
``interlock``        a hardware interlock faster than the camera tripped (a knock, a wire's tension);
``operator-pause``   an operator paused the procedure (not a fault of the system; never a stop).

Any active fault makes the gate drop the surgical laser in the same frame;
the steering decides how to pause, recover or stop (see :class:`LaserSteering`).
A fault stays active ``hold_frames`` after its last evidence, so that a
flickering cause does not switch the laser on and off.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["MonitorConfig", "FaultMonitor", "FAULT_NAMES", "directional_scale"]

FAULT_NAMES = ("no-frame", "stale-frame", "occlusion", "glare", "tissue-moving", "actuation", "spot-lost",
               "region-lost", "interlock", "operator-pause")


@dataclass(frozen=True)
class MonitorConfig:
    """Thresholds of the fault monitor and the stop rules (pixels, seconds, shares).

    stale_frames: an image older than the known latency by more than this many frame periods is stale.
    min_contrast_share: occlusion below this share of the first frame's contrast.
    max_saturated_gain: glare when the saturated share of the view grows by more than this.
    tissue_motion_px, motion_window_s, tissue_sigmas, tissue_motion_max_px, shift_noise_s: the tissue
        moves when its global shift changes over this window by more than the larger of
        ``tissue_motion_px`` and ``tissue_sigmas`` times the change's own running RMS over still
        windows (time constant ``shift_noise_s``; that noise term at most ``tissue_motion_max_px``: the
        shift's change over a still window is about 0.05 px RMS on the project's renderer; a
        weakly textured view or another camera can make it several times that).
    steady_s: the tissue is steady again after this long without motion (then re-plan).
    replan_px: re-plan when the tissue has moved by more than this since the last plan.
    actuation_window_s, actuation_min_px, actuation_tolerance, actuation_floor_px, actuation_sigmas: over
        this window, when the expected spot motion exceeds ``actuation_min_px``, the measured motion
        must match it to within ``actuation_tolerance`` of it plus a floor: the larger of
        ``actuation_floor_px`` and ``actuation_sigmas`` times the estimate's own per-frame prediction
        error (its innovation scale) over the window. The yardstick is the estimate's uncertainty,
        so a drive that is merely unlike the model's raises nothing.
    push_window_s, push_min_px, push_progress, push_one_way: over this longer window, when the
        commands pushed the spot one way (their sum at least ``push_one_way`` of their steps' lengths)
        by more than ``push_min_px`` and it went less than ``push_progress`` of that way,
        it does not follow (a stall that leaves the spot just short of a held reference). The
        short window misses that push: its per-frame excess is learnt into the innovation scale the
        short window's floor rests on, and this test asks no such floor: in a stall the spot does
        not move at all, in a drive unlike the model's it still goes most of the way.
    jump_px, jump_sigmas, jump_share: a frame-to-frame spot motion further than the larger of
        ``jump_px`` and ``jump_sigmas`` innovation scales, plus ``jump_share`` of the expected step,
        from the commanded one is a jump (actuation).
    hold_s: a fault stays active this long after its last evidence.
    spot_hidden_s: a spot unseen for less than this is hidden, not lost (a glint it passes over
        swallows it): the steering coasts and the surgical laser stays off, but no fault is raised.
        Longer, it is lost unless a glint lies within a spot diameter of where the model puts it.
    lost_stop_s, actuation_stop_s, pause_stop_s, region_wait_s: stop the procedure (or skip a
        region) after the spot has been lost, the actuators unresponsive, the procedure paused,
        or a region's tracker lost, for this long.
    """

    stale_frames: float = 1.5
    min_contrast_share: float = 0.5
    max_saturated_gain: float = 0.01
    tissue_motion_px: float = 0.8
    motion_window_s: float = 0.16
    tissue_sigmas: float = 4.0
    tissue_motion_max_px: float = 1.6
    shift_noise_s: float = 2.0
    steady_s: float = 0.32
    replan_px: float = 0.3
    actuation_window_s: float = 0.32
    actuation_min_px: float = 3.0
    actuation_tolerance: float = 0.5
    actuation_floor_px: float = 2.0
    actuation_sigmas: float = 6.0
    push_window_s: float = 2.0
    push_min_px: float = 6.0
    push_progress: float = 0.3
    push_one_way: float = 0.8
    jump_px: float = 2.0
    jump_sigmas: float = 8.0
    jump_share: float = 0.5
    hold_s: float = 0.4
    spot_hidden_s: float = 0.4
    lost_stop_s: float = 5.0
    actuation_stop_s: float = 8.0
    pause_stop_s: float = 30.0
    region_wait_s: float = 10.0
    #: The gate's prediction errors that the robust scale leaves out (slips) are kept this long (s):
    #: they bound the next one where a scale cannot (a stick-slip drive's slips are rare and large).
    #: 1 s: family member 4221 slips every ~0.4 s; 2 and 4 s cost the tune set (seeds 0-39) cover
    #: (runs >= 99 %: 95 % at 1 s, 92.5 % at 2 s, 90 % at 4 s).
    prediction_tail_s: float = 1.0


#: E|e| / sigma for a 2-D isotropic Gaussian error e of per-axis sigma (sqrt(pi / 2)): turns a
#: per-axis deviation into the mean-magnitude scale ``innovation_px`` is kept in.
_MEAN_NORM = float(np.sqrt(np.pi / 2))


def directional_scale(cov_px2: np.ndarray, direction) -> float:
    """The prediction error's scale along ``direction`` (px), in the units of ``innovation_px``
    (a mean magnitude): for an isotropic error both agree."""
    n = np.asarray(direction, float)
    n = n / max(float(np.hypot(*n)), 1e-12)
    return _MEAN_NORM * float(np.sqrt(max(float(n @ np.asarray(cov_px2, float) @ n), 0.0)))


class FaultMonitor:
    """Per-frame fault evidence with hold-off; see the module docstring.

    Args:
        config: thresholds.
        dt_s: the frame period: every window and hold is in seconds and turned into frames here.
    """

    _STRIDE = 8

    def __init__(self, config: MonitorConfig = MonitorConfig(), dt_s: float = 0.04):
        self.config = config
        self.dt = float(dt_s)
        self._until: dict[str, int] = {}
        self._frame = 0
        self._ref_contrast: float | None = None
        self._ref_saturated: float | None = None
        # (measured spot, expected step) per frame, over the longer of the actuation and push
        # windows (each test takes its own last frames of it); broken by a frame without either.
        self._motion: deque = deque(maxlen=self.frames(max(config.actuation_window_s, config.push_window_s)) + 1)
        # The commanded image motion summed over every frame, and (spot seen, that sum) when the
        # spot last followed: what :attr:`unexplained_px` measures from. Kept across the frames the
        # window tests cannot judge (a lost or partial spot, a pause), which a fault's hold lapses in.
        self._commanded = np.zeros(2)
        self._travel = 0.0  # ... and the length of the path it was commanded along
        self._seen: np.ndarray | None = None
        self._anchor: tuple[np.ndarray, np.ndarray, float] | None = None
        self._window_followed = False
        #: How many times the account of :attr:`unexplained_px` has started again.
        self.account_epoch = 0
        self._shifts: list[np.ndarray] = []
        self.jumped = False  # this frame's spot motion is a jump, or measured from one (learn nothing)
        self._suspect: tuple | None = None
        # (last trusted spot, commanded image motion since, frames since) across frames the spot
        # was not measured or not trusted (lost, partly behind a glint): the first measurement after
        # them is checked for a jump against it. Without it the window restarted unchecked there,
        # and a glint beside a hidden spot, taken for it, was steered to and the true spot's return
        # read as a knock (bench scenario 105: an actuation fault in a fault-free run).
        self._bridge: tuple[np.ndarray, np.ndarray, int] | None = None
        self._still = 0
        #: running RMS (px) of the tissue shift's change over a motion window while the tissue is still
        self.shift_noise_px = 0.0
        self._still_windows = 0
        self.innovation_px = 0.3  # running scale of the per-frame prediction error
        # ... and its direction: a robust running second moment (px²) of the error vector. A drive
        # that moves in stick-slip steps errs along the path, one that chatters in its play across it.
        self.innovation_cov_px2 = np.eye(2) * (0.3 / _MEAN_NORM) ** 2
        # The gate's prediction (where the spot will be at the end of this frame, across the frames
        # the image does not show yet) checked against the image that later shows that moment:
        # its error over the whole horizon, measured rather than extrapolated from one frame's.
        self.prediction_px = 0.0
        self.prediction_cov_px2 = np.zeros((2, 2))
        self.prediction_samples = 0
        # ... and the errors those leave out (slips), as measured, over the last ``prediction_tail_s``.
        self._tail: deque = deque()
        self._tail_frames = self.frames(config.prediction_tail_s)
        self.hold_frames = self.frames(config.hold_s)

    def frames(self, seconds: float) -> int:
        """A duration in whole frames (at least one)."""
        return max(1, int(round(seconds / self.dt)))

    # -- evidence ------------------------------------------------------------------------
    def tick(self) -> None:
        """Start a new frame."""
        self._frame += 1

    def raise_fault(self, name: str, frames: int | None = None) -> None:
        """Evidence for ``name`` in this frame; it stays active ``frames`` more (default: the hold)."""
        until = self._frame + (self.hold_frames if frames is None else frames)
        self._until[name] = max(self._until.get(name, -1), until)

    def active(self) -> frozenset[str]:
        """Faults active in this frame."""
        return frozenset(k for k, v in self._until.items() if v >= self._frame)

    def image(self, frame: np.ndarray) -> None:
        """Contrast and saturation of the view against the first frame's."""
        # Every 8th pixel of the red channel (the mucosa's brightest): statistics need no more,
        # and this costs tens of microseconds rather than a resize of the frame.
        small = np.ascontiguousarray(frame[::self._STRIDE, ::self._STRIDE, 2])
        sh, sw = small.shape
        core = small[sh // 6: sh - sh // 6, sw // 6: sw - sw // 6]
        contrast = float(cv2.Laplacian(core, cv2.CV_32F).std()) + float(core.std())
        saturated = float((small >= 250).mean())
        if self._ref_contrast is None:
            self._ref_contrast, self._ref_saturated = contrast, saturated
            return
        if contrast < self.config.min_contrast_share * self._ref_contrast:
            self.raise_fault("occlusion")
        if saturated > self._ref_saturated + self.config.max_saturated_gain:
            self.raise_fault("glare")

    def motion(self, measured_px: np.ndarray | None, expected_step_px: np.ndarray | None) -> None:
        """The spot's measured position and the image motion the commands should have made since
        the previous frame; None breaks the window (a frame without a measurement).

        A step that the commands do not explain is a suspect: that frame teaches nothing
        (``jumped``) and the gate refuses it, but only the next frame decides. If the spot stays
        where it jumped to, something moved it (a knock, a slipping wire): an actuation fault. If
        it is back on its way, the measurement glitched (a spot half over a glint): forgotten.
        """
        self.jumped = False
        if measured_px is None or expected_step_px is None:
            self._bridge_gap(expected_step_px if measured_px is None else None)
            self._motion.clear()
            self._suspect = None
            return
        measured = np.asarray(measured_px, float)
        expected = np.asarray(expected_step_px, float)
        innovation = None
        innovation_vec = None
        bridge, self._bridge = self._bridge, None
        if self._suspect is None and not self._motion and bridge is not None:
            # The first measurement after frames without a trusted one: where the commands have
            # sent the spot since the last, within the jump limit grown with the frames' count.
            last, moved, n = bridge
            bridged = moved + expected
            limit = self._jump_limit(bridged, n + 1)
            if float(np.hypot(*(measured - (last + bridged)))) > limit:
                self._suspect = (last, measured, bridged, None, limit)
                self.jumped = True
                return
        if self._suspect is not None:
            prev, jumped_to, e_jump, before, limit = self._suspect
            self._suspect = None
            self.jumped = True  # this frame's motion is measured from a suspect one: learn nothing
            stayed = float(np.hypot(*(measured - (jumped_to + expected))))
            back = float(np.hypot(*(measured - (prev + e_jump + expected))))
            if before is not None:
                # The frame before the jump may itself have been the glitch (the spot half over a
                # glint), and the "jump" the return from it: measure "back" from the one before too.
                pos2, e_prev = before
                back = min(back, float(np.hypot(*(measured - (pos2 + e_prev + e_jump + expected)))))
            # Only a clear verdict is a knock: the spot stays where it jumped, far from where it was going.
            if stayed < 0.5 * back and back > 0.5 * limit:
                self.raise_fault("actuation")
                # A knock is a fault, not how the drive moves: the error of the prediction the
                # jump spoilt is no slip the gate must allow for once the fault has passed.
                while self._tail and self._tail[-1][0] >= self._frame - 1:
                    self._tail.pop()
                self._motion.clear()
                self._motion.append((measured, expected))
                return
            expected = e_jump + expected  # a glitch: this frame continues from the one before it
        elif self._motion:
            step = measured - self._motion[-1][0]
            innov = float(np.hypot(*(step - expected)))
            limit = self._jump_limit(expected)
            if innov > limit:
                before = (self._motion[-2][0], self._motion[-1][1]) if len(self._motion) >= 2 else None
                self._suspect = (self._motion[-1][0], measured, expected, before, limit)
                self.jumped = True
                return
            innovation = innov
            innovation_vec = step - expected
        self._motion.append((measured, expected))
        self._window_followed = False
        raised = self._window_check() | self._push_check()
        if self._window_followed and not raised:
            self.followed()
        if innovation is not None and not raised and "actuation" not in self.active():
            # The estimate's own per-frame prediction error: a robust running scale, learnt only
            # while the spot follows. Learnt during a stall it would grow with the stall and hide it.
            self.innovation_px = 0.98 * self.innovation_px + 0.02 * min(innovation, 2 * self.innovation_px)
            cap = 2 * self.innovation_px
            e = innovation_vec * (min(1.0, cap / innovation) if innovation > 0 else 1.0)
            self.innovation_cov_px2 = 0.98 * self.innovation_cov_px2 + 0.02 * np.outer(e, e)

    def expected_spot(self, expected_step_px) -> tuple[np.ndarray, float] | None:
        """Where the next measurement should put the spot, and how far from there (px) it may lie
        before :meth:`motion` would take it for a jump: from the last trusted measurement (or
        across the frames since, :meth:`_bridge_gap`) moved by ``expected_step_px``, the image
        motion the commands should have made since. None where nothing says (no trusted spot, or
        a suspected jump the next frame must judge)."""
        if expected_step_px is None or self._suspect is not None:
            return None
        step = np.asarray(expected_step_px, float)
        if self._motion:
            return self._motion[-1][0] + step, self._jump_limit(step)
        if self._bridge is not None:
            last, moved, n = self._bridge
            return last + moved + step, self._jump_limit(moved + step, n + 1)
        return None

    def _jump_limit(self, expected: np.ndarray, frames: int = 1) -> float:
        """How far (px) a measurement may lie from where ``expected`` (the commanded image motion
        over ``frames`` frames) puts the spot before it is a jump: ``jump_px`` or ``jump_sigmas``
        innovation scales (grown as the square root of the frames), plus ``jump_share`` of the motion."""
        cfg = self.config
        return (max(cfg.jump_px, cfg.jump_sigmas * self.innovation_px * np.sqrt(frames))
                + cfg.jump_share * float(np.hypot(*expected)))

    def _bridge_gap(self, expected_step_px) -> None:
        """A frame without a trusted measurement: carry the last trusted spot across it, with the
        commanded motion (None: not known, or a pause: the bridge breaks). At most an actuation
        window's frames: over longer the model's error is no jump's yardstick."""
        if expected_step_px is None:
            self._bridge = None
            return
        step = np.asarray(expected_step_px, float)
        if self._bridge is None:
            if self._suspect is not None:
                # A suspected jump the next frame could not judge: it proved nothing, so the
                # bridge starts where the spot was before it (bench scenario 105, the paper's law:
                # the same glint, taken again two frames later, was otherwise accepted unchecked).
                prev, _, e_jump, _, _ = self._suspect
                self._bridge = (np.asarray(prev, float).copy(), np.asarray(e_jump, float).copy(), 1)
            elif self._motion:
                self._bridge = (self._motion[-1][0].copy(), np.zeros(2), 0)
            else:
                return
        last, moved, n = self._bridge
        self._bridge = (last, moved + step, n + 1) if n < self.frames(self.config.actuation_window_s) else None

    def commanded(self, step_px, measured_px=None, travel: bool = True) -> None:
        """The image motion the commands made this frame (px, from the model: None when it is not
        known) and the spot's measured position (None when not measured, or not trusted: partly
        hidden): the account :attr:`unexplained_px` keeps. Call once per frame, whatever else.
        ``travel`` False: the step does not count to :attr:`travel_px` (a probe's to and fro)."""
        if step_px is not None:
            step = np.asarray(step_px, float)
            self._commanded = self._commanded + step
            if travel:
                self._travel += float(np.hypot(*step))
        if measured_px is not None:
            self._seen = np.asarray(measured_px, float).copy()
            if self._anchor is None:
                self._anchor = (self._seen.copy(), self._commanded.copy(), self._travel)

    def followed(self, at_next: bool = False) -> None:
        """The spot follows the commands (a window test passed, a probe saw it): the account
        of :attr:`unexplained_px` starts again from here (``at_next``: from the next measurement,
        where motion since the last one was not accounted)."""
        self._anchor = None if at_next or self._seen is None else (self._seen.copy(), self._commanded.copy(),
                                                                   self._travel)
        self.account_epoch += 1
        if at_next:
            self._seen = None

    @property
    def unexplained_px(self) -> float:
        """How far (px) the commands have moved the spot, by the model, beyond where it is seen to
        have gone since it last followed them. A stall, a false spot held still (a glint taken
        for the spot) and a slipping wire grow it; a drive that follows keeps it near zero, since
        each window test that passes starts it again. A fault's hold lapses once the commands
        stop; this does not, until the spot is seen to follow."""
        if self._anchor is None or self._seen is None:
            return 0.0
        seen0, commanded0, _ = self._anchor
        return float(np.hypot(*((self._commanded - commanded0) - (self._seen - seen0))))

    @property
    def travel_px(self) -> float:
        """The length (px) of the path the commands moved the spot along, by the model, over the
        account of :attr:`unexplained_px`: a model's error grows with it (a lag, a gain a little
        off, while the spot is lost and searched for), a spot that does not follow errs by all of it."""
        return 0.0 if self._anchor is None else self._travel - self._anchor[2]

    def innovation_floor(self, px: float) -> None:
        """Raise the innovation's scale (and its isotropic second moment) to at least ``px``: the
        identification's measured noise floor."""
        self.innovation_px = max(self.innovation_px, float(px))
        iso = np.eye(2) * (self.innovation_px / _MEAN_NORM) ** 2
        if np.trace(iso) > np.trace(self.innovation_cov_px2):
            self.innovation_cov_px2 = iso

    def prediction(self, error_px, typical: bool = True) -> None:
        """The error (px, measured minus predicted) of a gate prediction once the image showing
        its moment has come; a robust running scale and second moment, as for the innovation.

        Only a ``typical`` error (not measured across a suspected jump) counts to the scale and
        second moment, and there no more than twice the scale; what they leave out (the slips of a
        drive that sticks) goes to :attr:`prediction_tail_px` as measured."""
        e = np.asarray(error_px, float)
        size = float(np.hypot(*e))
        cap = 2 * max(self.prediction_px, self.innovation_px)
        if not typical or (self.prediction_samples and size > cap):
            self._tail.append((self._frame, e.copy()))
        while self._tail and self._tail[0][0] <= self._frame - self._tail_frames:
            self._tail.popleft()
        if not typical:
            return
        if self.prediction_samples == 0:
            self.prediction_px, self.prediction_cov_px2 = size, np.outer(e, e)
        else:
            if size > cap:
                e, size = e * (cap / size), cap
            self.prediction_px = 0.98 * self.prediction_px + 0.02 * size
            self.prediction_cov_px2 = 0.98 * self.prediction_cov_px2 + 0.02 * np.outer(e, e)
        self.prediction_samples += 1

    @property
    def prediction_tail_px(self) -> np.ndarray:
        """(N, 2) the gate predictions' errors (px) over the last ``prediction_tail_s`` that the
        robust scale discounts (beyond twice it, or measured across a jump): the gate asks the
        predicted spot moved by any of them to stay allowed."""
        since = self._frame - self._tail_frames
        return np.array([e for f, e in self._tail if f > since], float).reshape(-1, 2)

    def _window_check(self) -> bool:
        """The window test of :meth:`motion`: over ``actuation_window_s``, does the spot's motion
        disagree with the commanded motion? Raises the actuation fault and returns True if so."""
        cfg = self.config
        n = self.frames(cfg.actuation_window_s)
        window = self._last_frames(n)
        if window is None:
            return False
        seen = window[-1][0] - window[0][0]
        expected_sum = np.sum([e for _, e in window[1:]], axis=0)
        size = float(np.hypot(*expected_sum))
        # The tolerance scales with the way the spot was expected to travel, not with where it was
        # expected to end up: a window that spans a stop (or a turn back) expects little net motion,
        # and a lag the model gets slightly wrong then shows as an error of the speed it stopped
        # from. A stalled drive is pushed one way, so there both are the same.
        travel = float(np.sum([np.hypot(*e) for _, e in window[1:]]))
        floor = self.actuation_floor
        if size < cfg.actuation_min_px:
            return False
        err = float(np.hypot(*(seen - expected_sum)))
        if err > cfg.actuation_tolerance * travel + floor:
            self.raise_fault("actuation")
            return True
        # Followed, which asks more than "no fault": the floor lets a spot that did not move at all
        # pass a window of small commands (a false spot held still, pushed slowly).
        if err <= 0.5 * size:
            self._window_followed = True
        return False

    @property
    def actuation_floor(self) -> float:
        """The window test's floor now (px): what it lets pass whatever the travel."""
        cfg = self.config
        return max(cfg.actuation_floor_px, cfg.actuation_sigmas * self.innovation_px *
                   np.sqrt(self.frames(cfg.actuation_window_s)))

    def _last_frames(self, n: int) -> list | None:
        """The last ``n`` + 1 (measured, expected) entries (``n`` frames of motion), or None while
        fewer are held."""
        if len(self._motion) <= n:
            return None
        return list(self._motion)[-(n + 1):]

    def _push_check(self) -> bool:
        """The push test of :meth:`motion`: over ``push_window_s``, did the commands push the
        spot one way by more than ``push_min_px`` while it went less than ``push_progress`` of
        that way? Raises the actuation fault and returns True if so."""
        cfg = self.config
        window = self._last_frames(self.frames(cfg.push_window_s))
        if window is None:
            return False
        steps = np.array([e for _, e in window[1:]])
        expected_sum = steps.sum(axis=0)
        size = float(np.hypot(*expected_sum))
        # One way: a drive chattering in its play is pushed to and fro, and its model's errors
        # there are the short window's to judge.
        if size < cfg.push_min_px or size < cfg.push_one_way * float(np.hypot(*steps.T).sum()):
            return False
        seen = window[-1][0] - window[0][0]
        if float(seen @ expected_sum) / size < cfg.push_progress * size:
            self.raise_fault("actuation")
            return True
        return False

    def tissue(self, shift_px: np.ndarray | None) -> bool:
        """The tissue's global shift this frame (None: not measured). True when it has just
        come to rest (steady for ``steady_s``): the moment to re-plan."""
        if shift_px is None:
            return False
        self._shifts.append(np.asarray(shift_px, float))
        n = self.frames(self.config.motion_window_s)
        if len(self._shifts) > n + 1:
            self._shifts.pop(0)
        if len(self._shifts) <= n:
            return False
        cfg = self.config
        steady = self.frames(cfg.steady_s)
        moved = float(np.hypot(*(self._shifts[-1] - self._shifts[0])))
        if moved > self.tissue_motion_limit_px:
            self.raise_fault("tissue-moving", steady - 1)
            self._still = 0
            return False
        # Learnt from still windows only, so that a motion never raises its own threshold; a plain
        # mean over the first windows, so that it is known within a few frames of the start.
        self._still_windows += 1
        rate = max(1.0 / self._still_windows, 1.0 / self.frames(cfg.shift_noise_s))
        self.shift_noise_px = float(np.sqrt((1 - rate) * self.shift_noise_px ** 2 + rate * moved ** 2))
        self._still += 1
        return self._still == steady

    @property
    def tissue_motion_limit_px(self) -> float:
        """The change of the tissue's shift over a motion window (px) beyond which it is moving."""
        cfg = self.config
        return max(cfg.tissue_motion_px, min(cfg.tissue_motion_max_px, cfg.tissue_sigmas * self.shift_noise_px))

    def settled_shift(self) -> np.ndarray | None:
        """The tissue's shift averaged over the last frames (less noise than one frame's)."""
        return None if not self._shifts else np.mean(self._shifts, axis=0)
