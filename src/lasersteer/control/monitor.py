"""Fault detection for the steering loop: what the images say about the camera, the tissue and the wires.

The controller is never told that something went wrong; it has to see it. Each
frame the monitor looks at what arrived and raises named faults:

``no-frame``         no image arrived this period;
``stale-frame``      the image is older than the camera's known latency (its capture stamp says so);
``occlusion``        the view lost most of its contrast (smoke, a lens in fog);
``glare``            far more of the view is saturated than at the start (a burst of reflections);
``tissue-moving``    the tissue moves in the image (phase correlation of quarter-size frames);
``actuation``        the spot does not move as commanded over the last frames (a stalled motor, a
                     slipping wire): measured and expected image motion disagree;
``spot-lost``        the laser spot is not found (out of view, hidden);
``region-lost``      the tracker of the region being treated reports failure.

Any active fault makes the gate drop the surgical laser in the same frame;
the steering decides how to pause, recover or stop (see :class:`LaserSteering`).
A fault stays active ``hold_frames`` after its last evidence, so that a
flickering cause does not switch the laser on and off.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["MonitorConfig", "FaultMonitor", "FAULT_NAMES"]

FAULT_NAMES = ("no-frame", "stale-frame", "occlusion", "glare", "tissue-moving", "actuation", "spot-lost",
               "region-lost")


@dataclass(frozen=True)
class MonitorConfig:
    """Thresholds of the fault monitor and the stop rules (pixels, frames, seconds).

    stale_frames: an image older than the known latency by more than this is stale.
    min_contrast_share: occlusion below this share of the first frame's contrast.
    max_saturated_gain: glare when the saturated share of the view grows by more than this.
    tissue_motion_px: tissue moving when the global shift changes by more than this over
        ``motion_frames`` frames (the shift's frame-to-frame noise is about 0.2 px).
    steady_frames: the tissue is steady again after this many still frames (then re-plan).
    replan_px: re-plan when the tissue has moved by more than this since the last plan.
    actuation_window, actuation_min_px, actuation_tolerance, actuation_floor_px: over this many
        frames, when the expected spot motion exceeds ``actuation_min_px``, the measured motion
        must match it to within this share of it plus the floor (the wires' friction and the
        rest of their play make slow corrections fall short by 1-2 px; that is no fault).
    jump_px: a frame-to-frame spot motion this far from the commanded one is a jump (actuation).
    hold_frames: a fault stays active this long after its last evidence.
    lost_stop_s, actuation_stop_s, pause_stop_s, region_wait_s: stop the procedure (or skip a
        region) after the spot has been lost, the actuators unresponsive, the procedure paused,
        or a region's tracker lost, for this long.
    """

    stale_frames: float = 1.5
    min_contrast_share: float = 0.5
    max_saturated_gain: float = 0.01
    tissue_motion_px: float = 0.8
    motion_frames: int = 4
    steady_frames: int = 8
    replan_px: float = 0.3
    actuation_window: int = 8
    actuation_min_px: float = 3.0
    actuation_tolerance: float = 0.5
    actuation_floor_px: float = 2.0
    jump_px: float = 2.0
    hold_frames: int = 10
    lost_stop_s: float = 5.0
    actuation_stop_s: float = 8.0
    pause_stop_s: float = 30.0
    region_wait_s: float = 10.0


class FaultMonitor:
    """Per-frame fault evidence with hold-off; see the module docstring."""

    _STRIDE = 8

    def __init__(self, config: MonitorConfig = MonitorConfig()):
        self.config = config
        self._until: dict[str, int] = {}
        self._frame = 0
        self._ref_contrast: float | None = None
        self._ref_saturated: float | None = None
        self._motion: list[tuple[np.ndarray, np.ndarray]] = []
        self._shifts: list[np.ndarray] = []
        self.jumped = False  # this frame's spot motion was a jump (learn nothing from it)
        self._still = 0

    # -- evidence ------------------------------------------------------------------------
    def tick(self) -> None:
        """Start a new frame."""
        self._frame += 1

    def raise_fault(self, name: str, frames: int | None = None) -> None:
        """Evidence for ``name`` in this frame; it stays active ``frames`` more (default ``hold_frames``)."""
        until = self._frame + (self.config.hold_frames if frames is None else frames)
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
        the previous frame; None breaks the window (a frame without a measurement)."""
        self.jumped = False
        if measured_px is None or expected_step_px is None:
            self._motion.clear()
            return
        if self._motion:
            # A jump no command explains (a wire slipping, a knock): at once, not after a window.
            step = np.asarray(measured_px, float) - self._motion[-1][0]
            if float(np.hypot(*(step - expected_step_px))) > self.config.jump_px:
                self.raise_fault("actuation")
                self.jumped = True
        self._motion.append((np.asarray(measured_px, float), np.asarray(expected_step_px, float)))
        n = self.config.actuation_window
        if len(self._motion) > n + 1:
            self._motion.pop(0)
        if len(self._motion) <= n:
            return
        seen = self._motion[-1][0] - self._motion[0][0]
        expected = np.sum([e for _, e in self._motion[1:]], axis=0)
        size = float(np.hypot(*expected))
        if size >= self.config.actuation_min_px and float(np.hypot(*(seen - expected))) > \
                self.config.actuation_tolerance * size + self.config.actuation_floor_px:
            self.raise_fault("actuation")

    def tissue(self, shift_px: np.ndarray | None) -> bool:
        """The tissue's global shift this frame (None: not measured). True when it has just
        come to rest (steady for ``steady_frames``): the moment to re-plan."""
        if shift_px is None:
            return False
        self._shifts.append(np.asarray(shift_px, float))
        n = self.config.motion_frames
        if len(self._shifts) > n + 1:
            self._shifts.pop(0)
        if len(self._shifts) <= n:
            return False
        if float(np.hypot(*(self._shifts[-1] - self._shifts[0]))) > self.config.tissue_motion_px:
            self.raise_fault("tissue-moving", self.config.steady_frames - 1)
            self._still = 0
            return False
        self._still += 1
        return self._still == self.config.steady_frames

    def settled_shift(self) -> np.ndarray | None:
        """The tissue's shift averaged over the last frames (less noise than one frame's)."""
        return None if not self._shifts else np.mean(self._shifts, axis=0)
