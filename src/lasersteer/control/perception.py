"""What the steering sees each frame: the spot, the tissue's shift, and which regions' trackers are lost.

A thin layer over :mod:`lasersteer.vision` so that the steering does not know how
tracking is scheduled (see :class:`lasersteer.vision.Tracker`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..vision.detect import DetectorConfig
from ..vision.track import SpotTracker

__all__ = ["Seen", "Perception"]


@dataclass(frozen=True, eq=False)
class Seen:
    """One frame's measurement: spot (x, y) px or None, its score, the tissue shift (px) or None,
    the ids of regions whose tracker is lost, whether the spot is partly behind a glint, and how
    far it stands above its frame's noise (robust standard deviations, :attr:`lasersteer.vision.
    SpotMeasurement.z`; 0 without a spot): what the laser gate trusts a spot by; and whether the
    tissue's shift is an older frame's (its last measurement found no reliable peak:
    :attr:`lasersteer.vision.Tracker.shift_stale`), so that where the regions are now is not known."""

    spot: np.ndarray | None
    confidence: float
    shift: np.ndarray | None
    lost_regions: frozenset
    partial: bool = False
    z: float = 0.0
    shift_stale: bool = False


class Perception:
    """Spot and region measurement for the steering.

    Args:
        regions: the plan's regions (in the first frame's coordinates).
        spot_diameter_px: the spot's diameter.
        detector: detector parameters.
        tracking: track the tissue and the regions (CSRT); without it only the spot is measured.
        region_every, shift_every: the tracker's schedule (frames).
    """

    def __init__(self, regions, spot_diameter_px: float, detector: DetectorConfig = DetectorConfig(),
                 tracking: bool = True, region_every: int = 100, shift_every: int = 2, background: bool = False):
        self.regions = list(regions)
        self.d = float(spot_diameter_px)
        self.detector = detector
        self.tracking = bool(tracking)
        self.region_every = int(region_every)
        self.shift_every = int(shift_every)
        self.background = bool(background)
        self.tracker = None
        self._spot = SpotTracker(self.d, detector)  # without tracking

    def measure(self, frame: np.ndarray, focus: int | None, expect=None) -> Seen:
        """Measure ``frame``; ``focus`` is the region being treated (its tracker is updated more
        often); ``expect``: (xy, within_px, min_z), where the spot should be, how far from there it
        may lie, and how strong one farther must be to be taken (:meth:`lasersteer.vision.SpotTracker.update`)."""
        if self.tracking:
            if self.tracker is None:
                from ..vision.track import Tracker

                self.tracker = Tracker(frame, self.regions, spot_diameter_px=self.d, region_every=self.region_every,
                                       shift_every=self.shift_every, config=self.detector,
                                       background=self.background)
            st = self.tracker.update(frame, focus=focus, expect=expect)
            spot = None if st.spot is None else np.array(st.spot)
            return Seen(spot, st.spot_confidence, np.asarray(st.shift_px, float),
                        frozenset(r.id for r in st.regions if r.lost), st.spot_partial, st.spot_z, st.shift_stale)
        m = self._spot.update(frame, expect)
        return Seen(None if m is None else np.array(m.xy), 0.0 if m is None else m.score, None, frozenset(),
                    m is not None and m.partial, 0.0 if m is None or m.z is None else float(m.z))

    @property
    def spot_colour(self) -> str:
        """The aiming beam's colour as the spot's tracker has it: one of
        :data:`lasersteer.vision.detect.SPOT_COLOURS`, or ``'auto'`` while it is not fixed yet."""
        spot = self.tracker.spot_tracker if self.tracker is not None else self._spot
        return spot.config.spot_colour

    @property
    def faint_spots_rejected(self) -> int:
        """Faint blobs the spot's tracker did not take, far from where the spot was expected."""
        spot = self.tracker.spot_tracker if self.tracker is not None else self._spot
        return int(spot.rejected_faint)

    @property
    def relocate_motion_px(self) -> float:
        """How far (px) a search by motion should move the spot for :meth:`relocate_spot` to judge
        the light that moved (:attr:`lasersteer.vision.SpotTracker.relocate_motion_px`)."""
        return self._spot.relocate_motion_px

    @property
    def shift_px(self) -> tuple[float, float] | None:
        """The tissue's last measured global shift (px), None without tracking."""
        return None if self.tracker is None else self.tracker.shift_px

    def relocate_spot(self, before: np.ndarray, after: np.ndarray, moved_px, still_xy=None, before_shift_px=None):
        """The spot found by its motion between ``before`` and ``after`` (the last frame measured),
        over which the drive was told to move it by ``moved_px``, the spot measured having stood
        still at ``still_xy``: the tracker follows it from there (:meth:`lasersteer.vision.SpotTracker.relocate`).
        A :class:`~lasersteer.vision.SpotMeasurement` or None."""
        if self.tracking and self.tracker is not None:
            return self.tracker.relocate_spot(before, after, moved_px, still_xy, before_shift_px)
        return self._spot.relocate(before, after, moved_px, still_xy)

    def detect_now(self) -> None:
        """Ask the tracker for a full detection (see :meth:`lasersteer.vision.Tracker.detect_now`)."""
        if self.tracker is not None:
            self.tracker.detect_now()

    @property
    def detecting(self) -> bool:
        """Whether a full detection runs in the background now."""
        return self.tracker is not None and self.tracker.detecting

    @property
    def last_detection(self):
        """The tracker's last full detection (:class:`lasersteer.vision.track.Redetection`) or None."""
        return None if self.tracker is None else self.tracker.last_detection

    def precise_shift(self, frame: np.ndarray) -> np.ndarray | None:
        """The tissue's shift since the first frame to ~0.1 px (None without tracking)."""
        return None if self.tracker is None else self.tracker.precise_shift(frame)
