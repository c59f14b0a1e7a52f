"""The laser gate: the one place that decides off | aim | surgical, every frame.

Whatever a controller asks for, the surgical laser is on only when all hold:
the controller asks for it (the desired point is on a scan segment), the spot
was detected in this frame standing clear of the frame's own noise (``min_spot_z`` robust standard
deviations: a camera's gain, exposure and noise cancel, where a contrast in grey levels is one
camera's), the measured spot lies in
the region being treated (its pixel polygon grown by ``margin_px``, at most
d/2; a negative margin shrinks it, a safety band for the image's latency and
the wires' backlash), it is within ``max_error_px`` of the desired path
(the controller passes the closest path point), its motion since the last frame
differs from the commanded motion by at most ``max_step_px`` (a jumping spot, a
wire's backlash letting go, is not where the latency-delayed image says), where it is
predicted to be by the end of the frame is allowed too (inset by the prediction's recent
error, and still allowed when moved by any one of its recent raw errors: a stick-slip
drive's rare slips), it is not in the plan's keep-out
zone (the no-fire mask grown by d/2, :mod:`lasersteer.planning.zones`; on its
boundary counts as in), the tissue's shift was measured in its last try (a tissue that moves
while its shift is not measured takes the regions away from the plan's pixels: 2.2 px in four
frames of the fault matrix's tissue shift), and no fault is active
(:mod:`lasersteer.control.monitor`).
Otherwise the aiming laser stays on (the spot must stay visible to be found
again), or everything is off when done.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from ..errors import PlanningError
from .monitor import _MEAN_NORM, directional_scale

__all__ = ["GateConfig", "LaserGate", "LASER_STATES"]

LASER_STATES = ("off", "aim", "surgical")


@dataclass(frozen=True)
class GateConfig:
    """Gate thresholds: pixels, seconds, and how clearly the spot is seen."""

    margin_px: float = -0.5
    max_error_px: float = 1.0
    #: The spot must stand this many robust standard deviations of its own frame's noise above it
    #: (:attr:`lasersteer.vision.SpotMeasurement.z`; the steering passes ``Seen.z``). Measured, not
    #: a contrast: the absolute score of 0.08 this replaced refused every faint spot a soft camera
    #: shows (0 % treated under the ``soft-raw`` look, where the spot is followed to tenths of a
    #: pixel), while glints taken for the spot clear any contrast (RESULTS.md, safety, 2026-12-24,
    #: "the gate trusts a spot by its own frame's noise"). Where the spot is is the prediction's
    #: measured error's to bound (``prediction_sigmas``), whatever the contrast.
    min_spot_z: float = 12.0
    max_step_px: float = 1.5
    #: Where the spot is predicted to be must lie this many times the prediction's own recent
    #: error (px, over the frames it predicts across) inside the allowed area, not only inside it:
    #: a drive that chatters in its play makes the prediction wrong by pixels, a calm one by tenths.
    prediction_sigmas: float = 2.0
    #: After a jump (a frame whose spot motion the commands do not explain by ``max_step_px``), the
    #: surgical laser waits this long (s) for the spot to move as commanded again: a drive in a
    #: limit cycle (a model whose play or timing is wrong) jumps every few frames, and between its
    #: jumps the image shows a spot that is already somewhere else.
    jump_hold_s: float = 0.2
    #: With the prediction's second moment known, the error's ellipse (at ``prediction_sigmas``)
    #: must lie inside the allowed area along both its axes, not only towards the nearest edge.
    ellipse_inset: bool = True


class LaserGate:
    """Decides the laser state from the plan's regions and the current measurement."""

    def __init__(self, regions, spot_diameter_px: float, config: GateConfig = GateConfig(), no_fire=None,
                 dt_s: float | None = None):
        if config.margin_px > spot_diameter_px / 2 + 1e-9:
            raise PlanningError(f"gate margin {config.margin_px} px exceeds half the spot diameter "
                                f"({spot_diameter_px / 2} px); the spot's rim would burn healthy tissue")
        self.config = config
        self._allowed = {r.id: (r.polygon.buffer(config.margin_px, join_style="mitre") if config.margin_px
                                else r.polygon) for r in regions}
        for g in self._allowed.values():
            shapely.prepare(g)
        self._edges = {k: g.boundary for k, g in self._allowed.items()}
        self._no_fire = no_fire
        if no_fire is not None:
            shapely.prepare(no_fire)
        #: Why the last decision was what it was ('allowed', 'off the path', 'fault', ...).
        self.reason = "none yet"
        # Decisions a jump holds the laser off for (``dt_s`` None: no hold), and since the last one.
        self._hold = 0 if dt_s is None else int(np.ceil(config.jump_hold_s / float(dt_s) - 1e-9))
        self._since_jump = self._hold + 1
        self._ellipse: tuple[bytes, np.ndarray] | None = None  # (error's bytes, its axes' ends)

    def allowed(self, region_id: int | None, xy, inset_px: float = 0.0, inset_cov_px2=None, tail_px=None) -> bool:
        """Whether the spot centre ``xy`` may burn in region ``region_id`` (at least ``inset_px``
        inside its allowed area and away from the keep-out zone).

        ``inset_cov_px2`` (2, 2), when given, replaces ``inset_px`` by a direction's own: the
        inset towards the nearest edge is ``prediction_sigmas`` times the error's scale along
        that edge's normal (an error along the edge does not take the spot out).
        ``tail_px`` (N, 2), when given: recent prediction errors (px); ``xy`` moved by any one of
        them must still lie in the allowed area and off the keep-out zone (a scale does not bound
        a stick-slip drive's rare slips; their own worst values do, edge, corner or narrow neck)."""
        if xy is None:
            return False
        p = (float(xy[0]), float(xy[1]))
        if not self.all_allowed(region_id, [p], inset_px, inset_cov_px2):
            return False
        return tail_px is None or self._survives(region_id, p, np.asarray(tail_px, float).reshape(-1, 2))

    def all_allowed(self, region_id: int | None, points, inset_px: float = 0.0, inset_cov_px2=None) -> bool:
        """Whether every spot centre of ``points`` (N, 2) may burn in region ``region_id``: the
        tests of :meth:`allowed` (its ``tail_px`` aside), on all the points at once (a decision
        tests eight points of the sweep ahead; one by one, that was a millisecond a frame)."""
        pts = np.asarray(points, float).reshape(-1, 2)
        if not len(pts):
            return True
        if region_id is None or region_id not in self._allowed or not np.isfinite(pts).all():
            return False
        x, y = pts[:, 0], pts[:, 1]
        area = self._allowed[region_id]
        if self._no_fire is not None and shapely.intersects_xy(self._no_fire, x, y).any():
            return False
        if not shapely.contains_xy(area, x, y).all():
            return False
        if inset_cov_px2 is not None:
            p = shapely.points(pts)
            for edge in (self._edges[region_id], self._no_fire):
                if edge is None:
                    continue
                # Each point's nearest point on the edge: the first end of its shortest line.
                near = shapely.get_coordinates(shapely.shortest_line(edge, p)).reshape(-1, 2, 2)[:, 0]
                away = pts - near
                dist = np.hypot(away[:, 0], away[:, 1])
                if (dist <= 1e-9).any():
                    return False
                if any(dist[i] < self.config.prediction_sigmas * directional_scale(inset_cov_px2, away[i])
                       for i in range(len(pts))):
                    return False
            # The nearest edge's normal is not the only way out: an error along the edge leaves
            # a curved or cornered area too (a drive chattering across the path near a bend).
            # The error's ellipse, at the same sigmas, must lie inside along both its axes.
            if self.config.ellipse_inset and not self._ellipse_inside(region_id, pts, inset_cov_px2):
                return False
        elif inset_px > 0:
            p = shapely.points(pts)
            if (shapely.distance(self._edges[region_id], p) < inset_px).any():
                return False
            if self._no_fire is not None and (shapely.distance(self._no_fire, p) < inset_px).any():
                return False
        return True

    def _ellipse_inside(self, region_id: int, pts: np.ndarray, cov_px2) -> bool:
        """The ends of the error ellipse's axes round each of ``pts`` (N, 2), at
        ``prediction_sigmas`` of the error's scale along each, lie in the allowed area and off the
        keep-out zone."""
        c = np.asarray(cov_px2, float)
        key = c.tobytes()
        if self._ellipse is None or self._ellipse[0] != key:
            # One decision tests several points against the same error: decompose it once.
            lam, axes = np.linalg.eigh(0.5 * (c + c.T))
            reach = self.config.prediction_sigmas * _MEAN_NORM * np.sqrt(np.maximum(lam, 0.0))
            self._ellipse = (key, np.concatenate([(axes * reach).T, -(axes * reach).T]))
        ends = (pts[:, None, :] + self._ellipse[1][None]).reshape(-1, 2)
        if not shapely.contains_xy(self._allowed[region_id], ends[:, 0], ends[:, 1]).all():
            return False
        return self._no_fire is None or not shapely.intersects_xy(self._no_fire, ends[:, 0], ends[:, 1]).any()

    def _survives(self, region_id: int, xy, tail_px: np.ndarray) -> bool:
        """``xy`` (already allowed) moved by each error of ``tail_px`` (N, 2) is still allowed."""
        if not len(tail_px):
            return True
        moved = tail_px + (float(xy[0]), float(xy[1]))
        if not shapely.contains_xy(self._allowed[region_id], moved[:, 0], moved[:, 1]).all():
            return False
        return self._no_fire is None or not shapely.intersects_xy(self._no_fire, moved[:, 0], moved[:, 1]).any()

    def decide(self, requested: str, region_id: int | None, measured_xy, spot_z: float, desired_xy,
               fault: bool = False, done: bool = False, predicted_xy=None, step_px: float | None = None,
               sweep_xy=None, prediction_error_px: float = 0.0, prediction_cov_px2=None,
               prediction_tail_px=None, tissue_unknown: bool = False) -> str:
        """The laser state for this frame.

        ``spot_z``: how far the measured spot stands above its frame's noise (robust standard
        deviations, :attr:`lasersteer.vision.SpotMeasurement.z`); under ``min_spot_z`` it is not trusted.
        ``predicted_xy``, when given, is where the spot is expected to be (the image is a frame
        or more old): it must lie in the region too; ``sweep_xy`` (N, 2), when given, are points
        of the segment the spot is predicted to sweep while this decision holds: every one must.
        ``step_px`` is the part of the measured spot's displacement since the previous frame that
        the commands do not explain (measured minus expected motion), if known.
        ``prediction_error_px``: how wrong such a prediction has recently been (px); the predicted
        points must lie ``prediction_sigmas`` times that inside the allowed area.
        ``prediction_cov_px2`` (2, 2): the same error's second moment, when known: then the inset
        towards an edge is the error's along that edge's normal (see :meth:`allowed`).
        ``prediction_tail_px`` (N, 2): the same errors' recent raw values; each predicted point
        moved by any one of them must still be allowed (see :meth:`allowed`).
        ``tissue_unknown``: the tissue's position is an older frame's (its shift's last measurement
        failed): the regions may have moved off the plan's pixels.
        """
        jumped = step_px is not None and step_px > self.config.max_step_px
        self._since_jump = 0 if jumped else self._since_jump + 1
        inset = self.config.prediction_sigmas * max(0.0, float(prediction_error_px))
        cov = None if prediction_cov_px2 is None else np.asarray(prediction_cov_px2, float)
        tail = None if prediction_tail_px is None else np.asarray(prediction_tail_px, float).reshape(-1, 2)
        state, self.reason = self._decide(requested, region_id, measured_xy, spot_z, desired_xy, fault, done,
                                          predicted_xy, step_px, sweep_xy, inset, cov, tail, tissue_unknown)
        return state

    def _decide(self, requested, region_id, measured_xy, spot_z, desired_xy, fault, done, predicted_xy,
                step_px, sweep_xy, inset=0.0, cov=None, tail=None, tissue_unknown=False) -> tuple[str, str]:
        if done:
            return "off", "done"
        if requested != "surgical":
            return "aim", "not asked"
        if fault:
            return "aim", "fault"
        if tissue_unknown:
            return "aim", "tissue not measured"
        if measured_xy is None:
            return "aim", "no spot"
        if not spot_z >= self.config.min_spot_z:  # (a NaN is not trusted either)
            return "aim", "weak spot"
        if self._since_jump == 0:  # this frame's step (``decide`` counts it)
            return "aim", "jump"
        if self._since_jump <= self._hold:
            return "aim", "settling after a jump"
        if desired_xy is None or np.hypot(measured_xy[0] - desired_xy[0], measured_xy[1] - desired_xy[1]) \
                > self.config.max_error_px:
            return "aim", "off the path"
        ahead = ([] if predicted_xy is None else [predicted_xy]) + ([] if sweep_xy is None else
                                                                   list(np.asarray(sweep_xy, float)))
        if not self.all_allowed(region_id, ahead, inset, cov):
            return "aim", "leaving the region"
        # The points are allowed (above): only the slips are left to test.
        if tail is not None and not all(self._survives(region_id, p, tail) for p in ahead):
            return "aim", "a recent slip would take it out"
        if not self.allowed(region_id, measured_xy):
            return "aim", "outside the region"
        return "surgical", "allowed"
