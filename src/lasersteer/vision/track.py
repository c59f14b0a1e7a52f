"""Tracking of the regions and the laser spot over frames (paper §II-A: CSRT), within a frame's time.

One CSRT update costs 10-25 ms on this project's machines; six of them per
frame would not fit a 40 ms frame, let alone leave time for control. So:

* the spot is searched every frame, in a small window around its last
  position (about a millisecond), and over the whole frame only when lost;
* the tissue's global shift is measured every ``shift_every`` frames by phase correlation of
  red-channel frames about 384 px wide (half size for 768x576; about a millisecond; red, clipped,
  because the laser hardly shows there; normalised by the light fall-off) and moves every
  region; :meth:`Tracker.precise_shift` refines it without 8-bit rounding when it matters;
* region trackers (OpenCV's CSRT, as in the paper) are updated round-robin,
  one every ``region_every`` frames, and correct their region's local motion:
  a region sits at its last CSRT box plus the global shift since that update
  (with ``background=True`` the CSRT calls run in a worker thread, OpenCV releasing the GIL,
  and a frame never waits for one);
* when a tracker reports failure the region is flagged lost; every
  ``redetect_every`` frames while any region is lost, the detector runs and
  detections are associated with lost regions by centroid distance (Hungarian
  assignment within a gate), which re-initialises their trackers. Ids never change.
  With ``background=True`` a full detection runs in a worker *process* at a lower
  priority, on one core, not in a thread that shares the interpreter with the
  loop answering frames (see :func:`detection_pool`; through ROS 2 it moved the
  image-to-command median by about 1 ms: RESULTS.md, ROS 2, 2026-12-22 night).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from ..errors import ImageError, NotAvailableError
from ..regions import Region
from .detect import (SPOT_COLOURS, DetectorConfig, SpotMeasurement, fill_spot, find_moved_spot,
                     find_spot, median_1d, with_spot_colour)
from .residues import detect_regions

__all__ = ["TrackedRegion", "TrackState", "Redetection", "Tracker", "SpotTracker", "check_frame", "detection_pool"]

#: How much lower than the control loop's the detection worker's scheduling priority is (nice).
DETECTION_NICE = 10


def _detection_worker() -> None:
    # A detection is measured and budgeted on one core: OpenCV's own threads would take the
    # second one from the loop answering frames. Lower priority: when a frame arrives, the
    # kernel runs its answer first (a thread of the same process could not be given less: it
    # would hold the interpreter lock while descheduled).
    cv2.setNumThreads(1)
    try:
        os.nice(DETECTION_NICE)
    except OSError:  # pragma: no cover - a sandbox that forbids it: same results, less headroom
        pass


def _load_models(config: DetectorConfig) -> None:
    # Run in the worker once when it starts, so that its first detection does not also pay for
    # starting the interpreter and loading the models (a second or two).
    if config.method != "classic":
        from .learned import default_model

        default_model()
        if config.method == "cnn" or config.cnn_veto > 0:
            from .cnn import default_cnn

            default_cnn()


def detection_pool():
    """One worker process for full detections in the background (:class:`concurrent.futures.
    ProcessPoolExecutor`, started by spawning: the caller may run threads, such as a ROS 2 node's,
    that a fork would copy in an unknown state). It runs at a lower priority (``DETECTION_NICE``)
    with OpenCV on one thread. A :class:`Tracker` loads the detector's models in it when it
    starts, so that its first detection does not pay for them."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"), initializer=_detection_worker)


#: BGR weights of luminance (ITU-R BT.601, as JPEG codes it).
_LUMA = np.array([0.114, 0.587, 0.299], np.float32)


def _change(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per pixel, how far the luminance of BGR uint8 ``a`` is from ``b``'s (grey levels, float32)."""
    return np.abs(a.astype(np.float32) @ _LUMA - b.astype(np.float32) @ _LUMA)


@dataclass(frozen=True, eq=False)
class TrackedRegion:
    """A region's current contour (N, 2) in pixels, its box (x, y, w, h), and whether it is lost."""

    id: int
    contour: np.ndarray
    bbox: tuple[int, int, int, int]
    lost: bool


@dataclass(frozen=True, eq=False)
class TrackState:
    """Result of one :meth:`Tracker.update`.

    spot: (x, y) pixels or None; spot_confidence: detection score (0 when None); spot_partial: the
    spot is partly behind a glint and its centre less sure (:attr:`SpotMeasurement.partial`);
    regions: every tracked region, ids as at initialisation; frame: frame index;
    shift_px: the tissue's global shift since the first frame, (dx, dy) pixels; spot_z: how far the
    spot stands above its frame's noise (:attr:`SpotMeasurement.z`; 0 when None); shift_stale: the
    last try to measure the shift found no reliable peak, so ``shift_px`` is an older frame's
    (:attr:`Tracker.shift_stale`).
    """

    frame: int
    spot: tuple[float, float] | None
    spot_confidence: float
    regions: tuple[TrackedRegion, ...]
    shift_px: tuple[float, float] = (0.0, 0.0)
    spot_partial: bool = False
    spot_z: float = 0.0
    shift_stale: bool = False


def _faint_elsewhere(m: SpotMeasurement | None, expect) -> bool:
    """Whether ``m`` is fainter than ``expect``'s strength and farther from its place than it allows."""
    if m is None or expect is None:
        return False
    xy, within_px, min_z = expect
    return (m.z is None or not m.z >= min_z) and float(np.hypot(m.xy[0] - xy[0], m.xy[1] - xy[1])) > within_px


class SpotTracker:
    """The laser spot followed from frame to frame: searched near its last position, over the
    whole frame when lost, the beam's colour fixed at the first clear spot (``'auto'``), and a
    memory of the tissue without the spot, so that a spot whose colour does not show is still
    found by the light it adds, and a blob of the beam's colour that adds no light (white tissue
    under a tinted light, a glint) is not taken for it (:func:`~lasersteer.vision.detect.find_spot`'s
    ``tissue``).

    The memory is the last frame the spot was found in, except within :attr:`keep_out_px` of
    the spot, where it keeps what it had: the tissue before the spot came, or nothing yet (the
    first spot's surroundings are unknown until the spot has moved off them; filling them in
    from round them painted a nearby residue's white into the memory). What it keeps becomes not
    known when the tissue just round it changes from one frame to the next far more than the view
    does (blood flooding the residue the spot stands on, or washed off it): kept, the tissue as it
    was showed as light the spot adds all round it, the spot was found 15 px off for frames, the
    memory took the true spot's place in with the blood, and once the blood was gone a false spot
    stood there while the tool moved away (fault matrix, ``tracker-loss``, seed 3). A frame with no spot
    found leaves it as it was (a spot missed would be taken into it), and while the spot is lost
    the search starts near where it was last seen, by the light it adds there, for up to
    ``forget_after`` frames; then the memory is dropped (lost that long, it may hold the spot
    itself: a spot once placed wrong leaves the true one in it). Whoever knows the tissue moved
    says so (:meth:`tissue_moved`; :class:`Tracker` does, from its global shift). With the test
    of each colour spot's added light it costs ~0.7 ms a frame at 768x576 (RESULTS.md, vision,
    2026-12-24 evening), and about as much again since that test also fits the added light's own
    spot, to catch a colour peak beside the spot (2026-12-24 late).

    Args:
        spot_diameter_px: the spot's diameter d, pixels.
        config: detector parameters (``spot_colour``, ``spot_search_radius_px``, ...).
        remember_tissue: keep the memory (off: the beam's colour only, as before it existed).
        forget_after: consecutive frames without a spot after which the memory is dropped.
    """

    def __init__(self, spot_diameter_px: float = 5.0, config: DetectorConfig = DetectorConfig(),
                 remember_tissue: bool = True, forget_after: int = 25):
        self.spot_diameter_px = float(spot_diameter_px)
        self.config = config  # its 'auto' spot colour fixed at the first clear spot
        self.remember_tissue = bool(remember_tissue)
        self.forget_after = max(1, int(forget_after))
        self._config0 = config  # as given: a spot found by its motion opens the colour again
        self.last: SpotMeasurement | None = None
        self._seen: tuple[float, float] | None = None  # where the spot was last found
        self._tissue: np.ndarray | None = None
        self._known: np.ndarray | None = None  # where the memory holds tissue seen without the spot
        #: (x, y, radius) px of the disc the memory kept from before the last frame (None: none).
        self._kept_disc: tuple[float, float, float] | None = None
        self._kept_buf: np.ndarray | None = None
        self._kept_box = None
        self._lost = 0
        #: Blobs shown not to be the spot (:meth:`relocate`): (x, y) px in the current view.
        self.decoys: list[tuple[float, float]] = []
        #: Faint blobs not taken, far from where the spot was expected (:meth:`update`'s ``expect``).
        self.rejected_faint = 0

    @property
    def keep_out_px(self) -> float:
        """Radius round the spot the memory is not refreshed in: the surgical beam's halo reaches
        about 1.4 d; twice d leaves room for a centre a pixel or two off."""
        return 2.0 * self.spot_diameter_px + 2.0

    @property
    def relocate_motion_px(self) -> float:
        """The least motion (px) a search by motion should give the spot for :meth:`relocate` to
        judge it by the light it adds: where it is now must lie outside the memory's keep-out round
        where it was, by its own diameter (a faint beam's colour alone does not clear the search)."""
        return self.keep_out_px + self.spot_diameter_px

    @property
    def xy(self) -> tuple[float, float] | None:
        """The last spot's centre (x, y) px, or None when the last frame had none."""
        return None if self.last is None else self.last.xy

    def update(self, frame: np.ndarray, expect=None) -> SpotMeasurement | None:
        """The spot in ``frame`` (BGR uint8) or None; remembers it and the tissue round it.

        ``expect``: (xy, within_px, min_z), where the spot should be by the commands, how far
        from there it may be, and the strength (:attr:`SpotMeasurement.z`) a spot farther than
        that must have to be taken: a faint blob there is more likely the frame's noise than a
        knocked spot, and followed, its surroundings would take the true spot into the memory.
        Such a blob is no spot (None; the memory stays as it was)."""
        m = None
        mem = self._tissue is not None and self._tissue.shape == frame.shape
        tissue, known = (self._tissue, self._known) if mem else (None, None)
        near = self.xy if self.xy is not None or not mem else self._seen
        kept = self._kept(frame.shape[:2]) if mem else None
        if near is not None:
            m = self._find(frame, near, tissue, known, kept)
        whole = m is None
        if whole:
            m = self._find(frame, None, tissue, known, kept)
        if _faint_elsewhere(m, expect):
            self.rejected_faint += 1
            m = None
        elif whole:
            self.config = with_spot_colour(self.config, m)
        self.last = m
        self._lost = 0 if m is not None else self._lost + 1
        if m is not None:
            self._seen = m.xy
            if self.remember_tissue:
                self._remember(frame, m.xy, mem)
        elif self._lost >= self.forget_after:
            self._tissue = self._known = self._seen = self._kept_disc = None
        return m

    def tissue_moved(self, by_px=None) -> None:
        """The tissue moved under the view (its global shift changed): what the memory kept round
        the spot is the tissue where it was, and the light the spot seems to add there would be
        the texture's displacement. All of it becomes not known; the next frame with a spot
        refreshes all but the spot's surroundings, which stay not known (the colour's word stands
        there) until the spot has moved off them. ``by_px`` ((dx, dy) px): how far it moved since
        this was last called, which the :attr:`decoys` follow (None: they are forgotten)."""
        if self._known is not None:
            self._known[:] = False
        if by_px is None:
            self.decoys = []
        else:
            self.decoys = [(x + float(by_px[0]), y + float(by_px[1])) for x, y in self.decoys]

    def _kept(self, shape) -> np.ndarray | None:
        """(H, W) bool: where the memory holds the tissue from before the last frame (the disc kept
        round the last spot), None where it holds none."""
        if self._kept_disc is None:
            return None
        x, y, r = self._kept_disc
        h, w = shape
        # One buffer, only the disc's box rewritten: a whole frame's mask made anew cost a tenth of
        # the tracking loop's frame. (What is returned is valid until the next call.)
        if self._kept_buf is None or self._kept_buf.shape != (h, w):
            self._kept_buf, self._kept_box = np.zeros((h, w), bool), None
        if self._kept_box is not None:
            self._kept_buf[self._kept_box] = False
        cx, cy, ro = int(round(x)), int(round(y)), int(r)
        x0, x1, y0, y1 = max(0, cx - ro), min(w, cx + ro + 1), max(0, cy - ro), min(h, cy + ro + 1)
        if x1 <= x0 or y1 <= y0:
            self._kept_box = None
            return self._kept_buf
        r2 = (np.arange(y0, y1)[:, None] - cy) ** 2 + (np.arange(x0, x1)[None, :] - cx) ** 2
        self._kept_box = (slice(y0, y1), slice(x0, x1))
        self._kept_buf[self._kept_box] = r2 <= ro * ro
        return self._kept_buf

    def _find(self, frame: np.ndarray, near, tissue, known, kept=None) -> SpotMeasurement | None:
        """:func:`find_spot`, with the :attr:`decoys` filled in from round them where it lands on one
        (a blob that stood still while the drive moved the spot outscores a faint spot for ever)."""
        m = find_spot(frame, near, self.spot_diameter_px, self.config, tissue=tissue, tissue_known=known,
                      tissue_kept=kept)
        r = 2.0 * self.spot_diameter_px
        if m is None or not any(np.hypot(m.xy[0] - x, m.xy[1] - y) <= r for x, y in self.decoys):
            return m
        mask = np.zeros(frame.shape[:2], np.uint8)
        for x, y in self.decoys:
            cv2.circle(mask, (int(round(x)), int(round(y))), int(np.ceil(r)), 1, -1)
        filled = cv2.inpaint(frame, mask, 3, cv2.INPAINT_TELEA)
        m = find_spot(filled, near, self.spot_diameter_px, self.config, tissue=tissue, tissue_known=known,
                      tissue_kept=kept)
        return None if m is None or any(np.hypot(m.xy[0] - x, m.xy[1] - y) <= r for x, y in self.decoys) else m

    def relocate(self, before: np.ndarray, after: np.ndarray, moved_px, still_xy=None) -> SpotMeasurement | None:
        """Look for the spot by its motion (:func:`~lasersteer.vision.detect.find_moved_spot`) between
        ``before`` and ``after`` (BGR uint8, the same still view), over which the drive was told to
        move it by ``moved_px`` ((dx, dy) px; None: by an amount not known yet, up to 8 spot
        diameters), while the spot measured stood still at ``still_xy``.
        Found, and a spot to :func:`~lasersteer.vision.detect.find_spot` there too (in the colour
        the light that moved tells, where it tells one), it is the spot from ``after`` on: the
        tissue memory is made again from ``before``, less where the spot was then (the old one was
        made round the blob, and may hold the true spot), and ``still_xy`` is a decoy that no
        search takes again. None (nothing changes) where no light moved so."""
        check_frame(before)
        check_frame(after)
        moved = find_moved_spot(before, after, self.spot_diameter_px, moved_px, still_xy)
        if moved is None:
            return None
        import dataclasses

        cfg = self._config0
        if cfg.spot_colour == "auto" and moved.colour in SPOT_COLOURS:
            cfg = dataclasses.replace(cfg, spot_colour=moved.colour)
        # ``before`` is the tissue without the spot, except where the spot was then: the memory
        # the spot search judges the light it adds by.
        h, w = after.shape[:2]
        yy, xx = np.mgrid[0:h, 0:w]
        if moved_px is None:
            # Where it was is not known: the tissue memory round where it is now is not either.
            was = np.asarray(moved.xy, float)
            known = (xx - was[0]) ** 2 + (yy - was[1]) ** 2 > (self.keep_out_px + 8.0 * self.spot_diameter_px) ** 2
        else:
            was = np.asarray(moved.xy, float) - np.asarray(moved_px, float)
            known = (xx - was[0]) ** 2 + (yy - was[1]) ** 2 > self.keep_out_px ** 2
        # The light that moved must also be a spot to the spot search, as this tracker will follow
        # it (by the colour it came in, or by the light it adds to the tissue as it was): a JPEG
        # camera's blocks change by 10-20 grey levels from frame to frame where they flip, and a
        # pair of them can pass for a light that went and came (held-out looks).
        def there(m):
            return m is not None and np.hypot(m.xy[0] - moved.xy[0], m.xy[1] - moved.xy[1]) <= self.spot_diameter_px

        m = find_spot(after, moved.xy, self.spot_diameter_px, cfg)
        if not there(m):
            m = find_spot(after, moved.xy, self.spot_diameter_px, cfg, tissue=before, tissue_known=known)
        if not there(m):
            return None
        self.config = cfg
        if still_xy is not None:
            self.decoys.append((float(still_xy[0]), float(still_xy[1])))
        self.last, self._seen, self._lost = m, m.xy, 0
        if self.remember_tissue:
            self._tissue, self._known = before.copy(), known
            self._remember(after, m.xy, True)
        return m

    def _remember(self, frame: np.ndarray, xy, mem: bool) -> None:
        h, w = frame.shape[:2]
        r = int(np.ceil(self.keep_out_px))
        cx, cy = int(round(xy[0])), int(round(xy[1]))
        x0, x1, y0, y1 = max(0, cx - r), min(w, cx + r + 1), max(0, cy - r), min(h, cy + r + 1)
        if not mem:
            self._tissue = frame.copy()
            self._known = np.ones((h, w), bool)
        self._kept_disc = (float(xy[0]), float(xy[1]), float(self.keep_out_px)) if mem else None
        if x1 <= x0 or y1 <= y0:
            np.copyto(self._tissue, frame)
            self._known[:] = True
            self._kept_disc = None
            return
        yy, xx = np.arange(y0, y1)[:, None], np.arange(x0, x1)[None, :]
        disc = (xx - xy[0]) ** 2 + (yy - xy[1]) ** 2 <= self.keep_out_px ** 2
        kept, kept_known = self._tissue[y0:y1, x0:x1].copy(), self._known[y0:y1, x0:x1].copy()
        if mem:
            if self._changed_round(frame, xy):
                kept_known[:] = False
            np.copyto(self._tissue, frame)  # in place: the memory is this tracker's own array
            self._known[:] = True
        else:
            kept_known[:] = False
        self._tissue[y0:y1, x0:x1][disc] = kept[disc]
        self._known[y0:y1, x0:x1][disc] = kept_known[disc]

    #: The tissue round the spot changed since the last frame when this share of a ring round
    #: what the memory keeps changed by more than ``_STALE_CHANGE`` times the frame's median change
    #: (a share, not the median: blood floods the residue, which the ring may only cross).
    _STALE_CHANGE = 6.0
    _STALE_SHARE = 0.15

    def _changed_round(self, frame: np.ndarray, xy) -> bool:
        """Whether the tissue just round what the memory keeps under the spot (a ring one spot
        diameter wide outside :attr:`keep_out_px`) changed since the last frame far more than the
        view's noise (blood flooding in or washed off, a light turned up): then what it keeps is
        the tissue as it was, not as it is, and would show as light the spot adds (or takes away)
        all round it."""
        h, w = frame.shape[:2]
        d = self.spot_diameter_px
        r_in, r_out = self.keep_out_px, self.keep_out_px + d
        r = int(np.ceil(r_out))
        cx, cy = int(round(xy[0])), int(round(xy[1]))
        bx0, bx1, by0, by1 = max(0, cx - r), min(w, cx + r + 1), max(0, cy - r), min(h, cy + r + 1)
        if bx1 <= bx0 or by1 <= by0:
            return False
        yy, xx = np.arange(by0, by1)[:, None], np.arange(bx0, bx1)[None, :]
        d2 = (xx - xy[0]) ** 2 + (yy - xy[1]) ** 2
        # Not what the memory keeps (its change is the spot's own light), nor what it does not know.
        ring = (d2 <= r_out ** 2) & (d2 > r_in ** 2) & self._known[by0:by1, bx0:bx1]
        if ring.sum() < 4 * d:
            return False
        # In luminance: a JPEG camera codes colour over 16 px blocks, so the spot's own colour
        # changes the ring round it as it moves (the memory was then marked not known at every
        # few frames of a scan and the spot lost with it: the `train` look, seed 2017, 21 of 67
        # frames); luminance is coded over 8 px blocks, within the keep-out, and blood, washing and
        # light change it as much.
        change = _change(frame[by0:by1, bx0:bx1], self._tissue[by0:by1, bx0:bx1])
        step = 16  # ~1700 samples: enough for a median, and 0.1 ms (every 8th pixel: 0.4 ms)
        known = self._known[::step, ::step]
        if not known.any():
            noise = 0.0
        else:
            whole = _change(frame[::step, ::step], self._tissue[::step, ::step])
            noise = median_1d(whole[known])
        return float(np.mean(change[ring] > self._STALE_CHANGE * max(noise, 1.0))) > self._STALE_SHARE


@dataclass(frozen=True, eq=False)
class Redetection:
    """A full detection during tracking: the frame index it ran on, the regions found (that
    frame's coordinates, px) and the tissue's shift (dx, dy) px since the first frame then."""

    frame: int
    regions: tuple[Region, ...]
    shift_px: tuple[float, float]


def check_frame(frame) -> None:
    """Raise ImageError unless ``frame`` is an (H, W, 3) uint8 BGR camera frame."""
    if not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[2] != 3 or frame.size == 0:
        raise ImageError(f"frames must be (H, W, 3) BGR uint8 arrays, got shape {getattr(frame, 'shape', None)}")
    if frame.dtype != np.uint8:
        raise ImageError(f"frames must be uint8, got {frame.dtype}")


def _csrt():
    create = getattr(cv2, "TrackerCSRT_create", None) or getattr(getattr(cv2, "TrackerCSRT", None), "create", None)
    if create is None:
        raise NotAvailableError("OpenCV's CSRT tracker is missing: install opencv-contrib-python-headless")
    return create()


def _bbox(contour: np.ndarray, pad: int, shape) -> tuple[int, int, int, int]:
    h, w = shape[:2]
    x0, y0 = np.floor(contour.min(axis=0)).astype(int) - pad
    x1, y1 = np.ceil(contour.max(axis=0)).astype(int) + pad
    x0, y0 = max(0, x0), max(0, y0)
    x1, y1 = min(w - 1, x1), min(h - 1, y1)
    return int(x0), int(y0), int(max(1, x1 - x0)), int(max(1, y1 - y0))


def _centre(box) -> np.ndarray:
    return np.array([box[0] + box[2] / 2.0, box[1] + box[3] / 2.0])


class _RegionTrack:
    """One region's CSRT tracker. With a ``pool`` its init and updates run in that worker (a
    CSRT call takes 10-25 ms, several frame periods' worth of a control budget) and their result
    is taken up by :meth:`poll` on a later frame; without one they run at once."""

    def __init__(self, region_id: int, contour: np.ndarray, frame: np.ndarray, pad: int, shift: np.ndarray,
                 pool=None):
        self.id = region_id
        self.pad = pad
        self.reset(contour, frame, shift, pool)

    def reset(self, contour: np.ndarray, frame: np.ndarray, shift: np.ndarray, pool=None) -> None:
        self.contour0 = np.asarray(contour, float)
        self.box0 = _bbox(self.contour0, self.pad, frame.shape)
        self.tracker = _csrt()
        # A job still running on the tracker this replaces is forgotten with it.
        self._job = None
        if pool is None:
            self.tracker.init(frame, self.box0)
        else:
            self._job = (pool.submit(self.tracker.init, frame.copy(), self.box0), None)
        self.offset = np.zeros(2)  # displacement measured by CSRT at its last update
        self.shift_at_update = shift.copy()
        self.lost = False

    def update(self, frame: np.ndarray, shift: np.ndarray, pool=None) -> None:
        if self._job is not None:
            return
        if pool is None:
            self._take(self.tracker.update(frame), shift)
        else:
            self._job = (pool.submit(self.tracker.update, frame.copy()), shift.copy())

    def poll(self) -> None:
        """Take up a finished background job's result (the tissue shift recorded is the one of
        the frame it ran on, so the region lands where that frame saw it plus the motion since)."""
        if self._job is None or not self._job[0].done():
            return
        fut, shift = self._job
        self._job = None
        if shift is not None:
            self._take(fut.result(), shift)
        else:
            fut.result()  # an init: raises here if OpenCV refused the box

    def _take(self, result, shift: np.ndarray) -> None:
        ok, box = result
        if not ok:
            self.lost = True
            return
        # Only the box centre: CSRT's scale estimate is noisy on low-texture residues.
        self.offset = _centre(box) - _centre(self.box0)
        self.shift_at_update = shift.copy()

    def contour(self, shift: np.ndarray) -> np.ndarray:
        return self.contour0 + self.offset + (shift - self.shift_at_update)

    def bbox(self, shift: np.ndarray) -> tuple[int, int, int, int]:
        d = np.round(self.offset + shift - self.shift_at_update).astype(int)
        return (self.box0[0] + int(d[0]), self.box0[1] + int(d[1]), self.box0[2], self.box0[3])


class Tracker:
    """Spot and region tracker; see the module docstring for the schedule.

    Args:
        frame: first frame (H, W, 3) BGR uint8.
        regions: regions to track (default: detected in ``frame``).
        spot_diameter_px: laser spot diameter d.
        region_every: update one region tracker every this many frames.
        redetect_every: while a region is lost, run the detector this often (frames).
        background: run those detections in a worker process (:func:`detection_pool`) and every
            CSRT init and update in a worker thread (a live camera's frames are never held up:
            their results are taken up on the first frame after they finish); off, they run in
            the frame that asks (simulations repeat exactly).
        association_gate_px: largest centroid distance for re-associating a detection.
        shift_every: measure the tissue's global shift every this many frames.
    """

    def __init__(self, frame: np.ndarray, regions: list[Region] | None = None, *, spot_diameter_px: float = 5.0,
                 region_every: int = 4, redetect_every: int = 10, association_gate_px: float = 40.0,
                 background: bool = False,
                 config: DetectorConfig = DetectorConfig(), pad_px: int = 8, shift_every: int = 1):
        check_frame(frame)
        self.config = config
        #: The spot's own tracking (its last measurement, the beam's colour once fixed, the tissue memory).
        self.spot_tracker = SpotTracker(spot_diameter_px, config)
        self.spot_diameter_px = float(spot_diameter_px)
        self.region_every = max(1, int(region_every))
        self.shift_every = max(1, int(shift_every))
        self.redetect_every = max(1, int(redetect_every))
        # A full detection takes several frame periods: in the background it never delays a frame's
        # answer (its result is used when it is ready); in the foreground runs repeat exactly.
        self._pool = None
        self._detector_pool = None
        self._pending = None
        if background:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lasersteer-csrt")
            self._detector_pool = detection_pool()
            self._detector_pool.submit(_load_models, config)
        self.gate = float(association_gate_px)
        if regions is None:
            regions = detect_regions(frame, config)
        self._cap = np.uint8(np.percentile(frame[:, :, 2], 97))
        self._light: dict[tuple[int, bool], np.ndarray] = {}  # (scale, exact): the first frame's light fall-off
        self._scale = max(1, int(round(frame.shape[1] / self._WORK_WIDTH_PX)))
        self._ref = self._normalised(frame, self._scale)
        self._ref_half = self._normalised(frame, 2, exact=True)
        self._window_half = cv2.createHanningWindow(self._ref_half.shape[::-1], cv2.CV_32F)
        self._window = cv2.createHanningWindow(self._ref.shape[::-1], cv2.CV_32F)
        self._shift = np.zeros(2)
        #: The last try to measure the tissue's shift found no reliable correlation peak: the
        #: shift is an older frame's, and where the tissue is now is not known (see :meth:`update`).
        self.shift_stale = False
        self._memory_shift = np.zeros(2)  # the shift when the spot's tissue memory was last valid
        self._tracks = [_RegionTrack(r.id, r.contour, frame, pad_px, self._shift, self._pool) for r in regions]
        self._next = 0
        self._frame = 0
        self._since_redetect = 0
        self._asked = False
        #: The last full detection after the first (the frame it ran on, its regions, the
        #: tissue's shift then), or None.
        self.last_detection: Redetection | None = None


    # The every-frame shift works on frames about this wide. At a quarter of 768 px (192) the
    # correlation peak of a weakly textured view is flat enough that 8-bit rounding and noise move
    # it by 0.6 px from frame to frame (family member 5024: windows of 0.83 px, a false
    # "tissue-moving"); at half size it moves by 0.14 px for 0.3-0.5 ms more a frame.
    _WORK_WIDTH_PX = 384
    # The spot's tissue memory is declared stale once the shift has moved this far from where it
    # was when the memory was last made valid: the shift's frame-to-frame noise is ~0.14 px on a
    # weakly textured view (above), a real motion moves it by many pixels (the fault matrix's
    # tissue shift: 14 px), and a memory a pixel off shows the texture's edges as added light.
    _MEMORY_SHIFT_PX = 1.0

    def _normalised(self, frame: np.ndarray, scale: int, exact: bool = False) -> np.ndarray:
        # The red channel, clipped below the first frame's brightest tissue: the green aiming
        # spot is nearly invisible in red, and clipping flattens the surgical beam's core and the
        # glints, which otherwise drag the tissue's shift by up to half a pixel. Divided by the
        # first frame's blur: the endoscope's light fall-off does not move with the tissue and
        # would pull the estimate towards zero (it is fixed to the camera: one blur suffices).
        h, w = frame.shape[:2]
        size = (max(1, w // scale), max(1, h // scale))
        if exact:  # no 8-bit rounding of the averages
            red = np.minimum(frame[:, :, 2], self._cap).astype(np.float32)
            small = cv2.resize(red, size, interpolation=cv2.INTER_AREA)
        else:
            # Averaged in 8 bits, then clipped: OpenCV's integer-ratio area average of an 8-bit
            # channel is ten times faster than the float one, and a 2x2 average hardly softens a
            # glint's core.
            small = cv2.resize(cv2.extractChannel(frame, 2), size, interpolation=cv2.INTER_AREA)
            small = np.minimum(small, self._cap).astype(np.float32)
        light = self._light.get((scale, exact))
        if light is None:
            light = self._light[(scale, exact)] = np.maximum(cv2.GaussianBlur(small, (0, 0), 24.0 / scale), 1.0)
        small = small / light
        sh, sw = small.shape
        return np.ascontiguousarray(small[sh // 8: sh - sh // 8, sw // 8: sw - sw // 8])

    def _global_shift(self, frame: np.ndarray) -> np.ndarray:
        (dx, dy), response = cv2.phaseCorrelate(self._ref, self._normalised(frame, self._scale), self._window)
        # No reliable peak (smoke, glare; and, while the tissue moves, one frame in 15 of the
        # renderer's, whose correlation then peaks tens of pixels off: RESULTS.md, safety,
        # 2026-12-24, "a tissue shift measured late"): keep the last estimate, and say it is old.
        self.shift_stale = response < 0.05
        if self.shift_stale:
            return self._shift
        return np.array([dx, dy]) * self._scale

    def precise_shift(self, frame: np.ndarray) -> np.ndarray:
        """The tissue's shift since the first frame, (dx, dy) pixels, to about 0.1 px (half-size
        phase correlation, ~3 ms): for re-planning once the tissue is still, not every frame."""
        check_frame(frame)
        (dx, dy), _ = cv2.phaseCorrelate(self._ref_half, self._normalised(frame, 2, exact=True), self._window_half)
        return np.array([dx, dy]) * 2.0

    def update(self, frame: np.ndarray, focus: int | None = None, expect=None) -> TrackState:
        """Process the next frame and return the spot and the regions.

        ``focus``: the id of the region that matters most now (the one being treated); every
        other CSRT slot goes to it, so that its loss is seen twice as fast. ``expect``: where the
        spot should be (:meth:`SpotTracker.update`).
        """
        check_frame(frame)
        self._frame += 1
        m = self.spot_tracker.update(frame, expect)
        if self._frame % self.shift_every == 0:
            self._shift = self._global_shift(frame)
            if np.hypot(*(self._shift - self._memory_shift)) > self._MEMORY_SHIFT_PX:
                self.spot_tracker.tissue_moved(self._shift - self._memory_shift)
                self._memory_shift = self._shift.copy()
        for t in self._tracks:
            t.poll()
        live = [t for t in self._tracks if not t.lost]
        if live and self._frame % self.region_every == 0:
            slot = self._frame // self.region_every
            focused = [t for t in live if t.id == focus]
            if focused and slot % 2 == 0:
                t = focused[0]
            else:
                t = live[self._next % len(live)]
                self._next += 1
            t.update(frame, self._shift, self._pool)
        lost = any(t.lost for t in self._tracks)
        if lost:
            self._since_redetect += 1
        if self._pending is not None and self._pending[0].done():
            fut, shot, k, shift = self._pending
            self._pending = None
            self._found(shot, fut.result(), k, shift)
        elif lost and self._since_redetect >= self.redetect_every and self._pending is None:
            self._since_redetect = 0
            self._detect(frame)
        if self._asked and self._pending is None:
            self._asked = False
            self._detect(frame)
        regions = tuple(TrackedRegion(t.id, t.contour(self._shift), t.bbox(self._shift), t.lost) for t in self._tracks)
        return TrackState(self._frame, None if m is None else m.xy, 0.0 if m is None else m.score, regions,
                          (float(self._shift[0]), float(self._shift[1])), m is not None and m.partial,
                          0.0 if m is None or m.z is None else float(m.z), self.shift_stale)

    @property
    def shift_px(self) -> tuple[float, float]:
        """The tissue's global shift since the first frame, (dx, dy) px, as last measured."""
        return float(self._shift[0]), float(self._shift[1])

    def relocate_spot(self, before: np.ndarray, after: np.ndarray, moved_px, still_xy=None,
                      before_shift_px=None) -> SpotMeasurement | None:
        """:meth:`SpotTracker.relocate` on the last frame ``after``; ``before`` is first shifted by
        how far the tissue moved since it was taken (``before_shift_px``: :attr:`shift_px` then),
        so that the tissue's own motion is not taken for the spot's."""
        if before_shift_px is not None:
            dx, dy = self._shift - np.asarray(before_shift_px, float)
            if np.hypot(dx, dy) > 0.25:
                h, w = before.shape[:2]
                before = cv2.warpAffine(before, np.float32([[1, 0, dx], [0, 1, dy]]), (w, h),
                                        flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return self.spot_tracker.relocate(before, after, moved_px, still_xy)

    def detect_now(self) -> None:
        """Ask for a full detection on the next frame (in the worker with ``background``); its
        regions are then :attr:`last_detection`, and lost regions are re-associated with them."""
        self._asked = True

    @property
    def detecting(self) -> bool:
        """Whether a full detection is running in the worker now."""
        return self._pending is not None

    def _detect(self, frame: np.ndarray) -> None:
        shift = (float(self._shift[0]), float(self._shift[1]))
        # The aiming beam is parked on a lost residue while the steering waits for it (fill_spot).
        frame = fill_spot(frame, self.spot_tracker.xy, self.spot_diameter_px)
        if self._detector_pool is None:
            self._found(frame, detect_regions(frame, self.config), self._frame, shift)
        else:
            shot = frame.copy()
            self._pending = (self._detector_pool.submit(detect_regions, shot, self.config), shot, self._frame, shift)

    def _found(self, frame: np.ndarray, found, frame_index: int, shift) -> None:
        self.last_detection = Redetection(frame_index, tuple(found), shift)
        self._reassociate(frame, found)

    def mark_lost(self, region_id: int) -> None:
        """Flag a region's tracker as failed (an operator's call, or fault injection): it is
        re-detected and re-associated like any lost region."""
        for t in self._tracks:
            if t.id == region_id:
                t.lost = True
                return
        raise KeyError(region_id)

    def _reassociate(self, frame: np.ndarray, found=None) -> None:
        found = detect_regions(frame, self.config) if found is None else found
        lost = [t for t in self._tracks if t.lost]
        if not found or not lost:
            return
        live_c = [t.contour(self._shift).mean(axis=0) for t in self._tracks if not t.lost]
        # Detections that a live track already explains are not candidates.
        cand = [r for r in found if not live_c or min(np.hypot(*(r.contour.mean(axis=0) - c)) for c in live_c) > self.gate]
        if not cand:
            return
        cost = np.array([[np.hypot(*(t.contour(self._shift).mean(axis=0) - r.contour.mean(axis=0))) for r in cand]
                         for t in lost])
        rows, cols = linear_sum_assignment(cost)
        for i, j in zip(rows, cols):
            if cost[i, j] <= self.gate:
                lost[i].reset(cand[j].contour, frame, self._shift, self._pool)
