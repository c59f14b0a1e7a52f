"""Faults the simulator can inject into a procedure, each a scenario (``lasersteer simulate --fault KIND``).

A :class:`Fault` is a kind, an onset and a duration (seconds from the end of
start-up identification, so that a fault lands mid-procedure whatever the
controller), and a magnitude whose unit depends on the kind. The closed loop
(:mod:`lasersteer.sim.loop`) applies them to the camera, the tissue or the
plant; the controller is never told, it has to notice.

========================  ====================================================  =====================
kind                      what happens                                          magnitude
========================  ====================================================  =====================
``dropped-frames``        the camera delivers nothing for a burst of frames,    share of frames lost
                          and at random in the window                           in the window
``smoke``                 a smoke plume veils the view (contrast falls)         veil opacity, 0-1
``glare``                 a burst of saturating reflections over the view       glare blobs per frame
``spot-out-of-view``      the tool is knocked: the spot leaves the field of     jump, px at the spot
                          view and comes back when the push ends
``spot-gone``             as above, but it never comes back (a stop, reported)  jump, px at the spot
``stall``                 the actuator that moves the spot most stops           (unused)
                          responding (on the Panda: wire motor 1)
``wire-slip``             a wire slips on its pulley: the spot jumps            jump, px at the spot
``latency-spike``         frames arrive late (an old frame is delivered)        extra frames of delay
``tissue-shift``          the tissue moves (patient, endoscope): the regions    shift, px
                          move in the image, the plan must follow
``tracker-loss``          blood covers the region being treated and its         (unused)
                          tracker reports failure until it clears
========================  ====================================================  =====================
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError

__all__ = ["Fault", "FAULT_KINDS", "FaultInjector", "default_fault", "veil", "add_glare", "cover"]

#: Default onset (s after identification), duration (s) and magnitude per kind.
_DEFAULTS = {
    "dropped-frames": (6.0, 3.0, 0.5),
    "smoke": (6.0, 2.0, 0.85),
    "glare": (6.0, 1.5, 6.0),
    "spot-out-of-view": (6.0, 1.0, 500.0),
    "spot-gone": (6.0, 1e9, 500.0),
    "stall": (6.0, 2.0, 0.0),
    "wire-slip": (6.0, 0.0, 4.0),
    "latency-spike": (6.0, 1.0, 5.0),
    "tissue-shift": (6.0, 1.0, 14.0),
    "tracker-loss": (6.0, 3.0, 0.0),
}
FAULT_KINDS = tuple(_DEFAULTS)


@dataclass(frozen=True)
class Fault:
    """One injected fault: ``kind`` (see the module table), onset and duration in seconds, magnitude."""

    kind: str
    start_s: float
    duration_s: float
    magnitude: float

    def __post_init__(self):
        if self.kind not in _DEFAULTS:
            raise InputError(f"unknown fault {self.kind!r}; choose one of: {', '.join(FAULT_KINDS)}")
        if not (np.isfinite(self.start_s) and self.start_s >= 0 and self.duration_s >= 0):
            raise InputError(f"fault {self.kind}: onset and duration must be non-negative seconds")

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def active(self, t_s: float) -> bool:
        """Whether the fault is on at ``t_s`` (seconds on the fault clock)."""
        return self.start_s <= t_s < self.end_s


def default_fault(kind: str, start_s: float | None = None) -> Fault:
    """The scenario for ``kind`` with its default timing and magnitude."""
    if kind not in _DEFAULTS:
        raise InputError(f"unknown fault {kind!r}; choose one of: {', '.join(FAULT_KINDS)}")
    s, d, m = _DEFAULTS[kind]
    return Fault(kind, s if start_s is None else float(start_s), d, m)


def veil(image: np.ndarray, opacity: float, rng: np.random.Generator) -> np.ndarray:
    """Smoke: blend the frame towards an uneven grey-white haze of the given opacity (0-1)."""
    h, w = image.shape[:2]
    low = cv2.resize(rng.uniform(0.7, 1.0, (6, 8)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    a = np.clip(opacity * low, 0, 1)[..., None]
    haze = np.float32(200.0)
    return np.clip(image.astype(np.float32) * (1 - a) + haze * a, 0, 255).astype(np.uint8)


def add_glare(image: np.ndarray, n_blobs: int, rng: np.random.Generator) -> np.ndarray:
    """Glare: large saturated white reflections with bloom, at random places."""
    h, w = image.shape[:2]
    g = np.zeros((h, w), np.float32)
    for _ in range(int(n_blobs)):
        c = (int(rng.uniform(0.15 * w, 0.85 * w)), int(rng.uniform(0.15 * h, 0.85 * h)))
        ax = (int(rng.uniform(15, 60)), int(rng.uniform(8, 30)))
        cv2.ellipse(g, c, ax, float(rng.uniform(0, 180)), 0, 360, 1.0, -1)
    g = cv2.GaussianBlur(g, (0, 0), 6.0)
    out = image.astype(np.float32) + 400.0 * g[..., None]
    return np.clip(out, 0, 255).astype(np.uint8)


def cover(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Blood over ``mask``: dark red, opaque, with a soft rim."""
    a = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), 2.0)[..., None]
    blood = np.array([25, 20, 120], np.float32)  # BGR
    return np.clip(image.astype(np.float32) * (1 - a) + blood * a, 0, 255).astype(np.uint8)


class FaultInjector:
    """Applies faults to the camera, the tissue and the plant, on the fault clock.

    The closed loop calls, every frame: :meth:`plant_events` (stalls, slips, knocks, and the
    tracker failure, through the drive's hooks: :class:`lasersteer.sim.family.Drive`), :meth:`tissue_offset`, :meth:`extra_latency` and :meth:`camera`.
    ``t_f`` is the fault clock (seconds after start-up identification; None before).
    """

    def __init__(self, faults, drive, rng: np.random.Generator):
        self.faults = tuple(faults)
        self.drive = drive
        self.rng = rng
        self.started: set[int] = set()
        self.ended: set[int] = set()
        ang = rng.uniform(0, 2 * np.pi)
        self.direction = np.array([np.cos(ang), np.sin(ang)])
        self.blood_region: int | None = None
        self._jolts: list[str] = []

    def active(self, t_f: float | None) -> list:
        return [] if t_f is None else [f for f in self.faults if f.active(t_f)]

    def plant_events(self, t_f: float | None, steer) -> None:
        if t_f is None:
            return
        stalled = False
        self._jolts = []
        for i, f in enumerate(self.faults):
            onset = i not in self.started and t_f >= f.start_s
            end = f.duration_s < 1e8 and i not in self.ended and t_f >= f.end_s
            if onset:
                self.started.add(i)
                if f.kind in ("wire-slip", "spot-out-of-view", "spot-gone"):
                    self.drive.displace(f.magnitude * self.direction)
                    self._jolts.append(f.kind)
                if f.kind == "tracker-loss":
                    rid = steer.current_region() or steer.next_region()
                    self.blood_region = rid
                    if rid is not None and steer.tracker is not None:
                        steer.tracker.mark_lost(rid)
            if f.kind == "stall" and f.active(t_f):
                stalled = True
            if end and i in self.started:
                self.ended.add(i)
                if f.kind == "spot-out-of-view":
                    self.drive.displace(-f.magnitude * self.direction)
                    self._jolts.append(f.kind)
        self.drive.set_stalled(stalled)

    def knocked(self, t_f: float | None) -> bool:
        """Whether a knock or a slip (a sudden load on the wires) began or ended in this frame: what a
        wire-tension sensor at 1 kHz sees within a few milliseconds."""
        return bool(self._jolts)

    def tissue_offset(self, t_f: float | None) -> np.ndarray:
        off = np.zeros(2)
        if t_f is None:
            return off
        for f in self.faults:
            if f.kind == "tissue-shift" and t_f >= f.start_s:
                share = 1.0 if f.duration_s <= 0 else min(1.0, (t_f - f.start_s) / f.duration_s)
                off = off + f.magnitude * share * self.direction
        return off

    def extra_latency(self, t_f: float | None) -> int:
        return int(sum(f.magnitude for f in self.active(t_f) if f.kind == "latency-spike"))

    def bleeding(self, t_f: float | None) -> bool:
        return self.blood_region is not None and any(f.kind == "tracker-loss" for f in self.active(t_f))

    def camera(self, frame, t_f: float | None, scene=None, spot_xy=None, laser: str = "aim"):
        """The image the camera delivers (None when the frame is dropped). While blood covers a
        region, ``frame`` is rendered without the spot, which is drawn on top of the blood."""
        img = frame.image
        if self.bleeding(t_f):
            img = cover(img, frame.labels == self.blood_region)
            scene.draw_spot(img, spot_xy, laser)
        for f in self.active(t_f):
            if f.kind == "dropped-frames":
                burst = t_f - f.start_s < 0.2  # five frames in a row, then at random
                if burst or self.rng.uniform() < f.magnitude:
                    return None
            elif f.kind == "smoke":
                img = veil(img, f.magnitude, self.rng)
            elif f.kind == "glare":
                img = add_glare(img, f.magnitude, self.rng)
        return img
