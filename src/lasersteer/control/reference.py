"""The reference: where the spot should be along the plan's path, and how fast it moves there.

The path is the plan's segments sampled every half pixel, each sample knowing
its segment kind (scan or transit), its region and the local curvature. A
speed profile is set once along it (after Seon, Tamadazte & Andreff, T-RO 2015:
the velocity profile is decoupled from the geometry): the nominal scan or
transit speed, slower in curves (speed^2 x curvature under a lateral
acceleration), at most what the drive can do in the path's direction there
(from the identified Jacobian and the declared velocity limits), and reached
and left under an acceleration limit, so that the reference slows into a scan,
a corner or a single shot rather than jumping. The reference then advances in
time along that profile, slowed smoothly (not stopped) when the spot lags.
"""

from __future__ import annotations

import numpy as np

from ..errors import PlanningError
from ..geometry import arc_length, resample_polyline

__all__ = ["PathReference"]


class PathReference:
    """The plan's path, densely sampled, with its speed profile and the reference's position on it.

    Args:
        plan: the plan (image pixels).
        step_px: sampling step.
    """

    def __init__(self, plan, step_px: float = 0.5):
        pts, scan, region, shot, power = [], [], [], [], []
        for seg in plan.segments:
            dense = resample_polyline(seg.points, step_px) if len(seg.points) > 1 else seg.points
            is_shot = seg.kind == "scan" and len(seg.points) == 1
            share = np.ones(len(dense))
            if seg.power is not None and len(seg.points) > 1:
                # The planned power, read at each dense sample's arc length along the segment.
                c = arc_length(seg.points)
                cd = arc_length(dense)
                share = np.interp(cd, c, np.asarray(seg.power, float))
            if pts and not is_shot:
                if len(dense) > 1 and np.allclose(pts[-1][-1], dense[0]):
                    dense, share = dense[1:], share[1:]
            if len(dense) == 0:
                continue
            pts.append(dense)
            power.append(share)
            scan.append(np.full(len(dense), seg.kind == "scan"))
            region.append(np.full(len(dense), -1 if seg.region is None else seg.region))
            shot.append(np.full(len(dense), is_shot))
        if not pts:
            raise PlanningError("the plan has no path to follow")
        self.step_px = float(step_px)
        self.pts = np.vstack(pts)
        self.scan = np.concatenate(scan)
        self.region = np.concatenate(region)
        self.is_shot = np.concatenate(shot)
        #: the plan's power share (0-1) at each sample: its dose plan on scans, 1 elsewhere.
        self.power = np.concatenate(power)
        seg = np.hypot(*np.diff(self.pts, axis=0).T)
        self.s = np.concatenate([[0.0], np.cumsum(seg)])
        self.length = float(self.s[-1])
        tang = np.gradient(self.pts, axis=0) if len(self.pts) > 1 else np.array([[1.0, 0.0]])
        norm = np.hypot(tang[:, 0], tang[:, 1])
        self.tangent = tang / np.maximum(norm, 1e-12)[:, None]
        # Curvature from the turning of the tangent per unit length, smoothed over ~2 px. A repeated
        # point (a pass that ends where a shot sits) has no length: floored at half a sample, it reads
        # as the sharp corner it is, not as an infinite curvature.
        ang = np.unwrap(np.arctan2(self.tangent[:, 1], self.tangent[:, 0]))
        ds = np.maximum(np.gradient(self.s), 0.5 * step_px) if len(self.s) > 1 else np.ones(1)
        kappa = np.abs(np.gradient(ang) / ds) if len(ang) > 1 else np.zeros(1)
        self.kappa = np.convolve(kappa, np.ones(5) / 5, mode="same")
        self.shot_s = self.s[self.is_shot]
        self.speed = np.zeros(len(self.s))
        self.sigma = 0.0

    # -- geometry -----------------------------------------------------------------------------
    def index(self, sigma: float) -> int:
        """Index of the sample at or before arc length ``sigma``."""
        return int(min(len(self.s) - 1, max(0, np.searchsorted(self.s, sigma, side="right") - 1)))

    def point(self, sigma: float) -> np.ndarray:
        """The path point at arc length ``sigma`` (px), interpolated."""
        i = self.index(sigma)
        if i >= len(self.s) - 1:
            return self.pts[-1].copy()
        t = (sigma - self.s[i]) / max(self.s[i + 1] - self.s[i], 1e-12)
        return self.pts[i] + t * (self.pts[i + 1] - self.pts[i])

    def nearest(self, xy: np.ndarray, s_lo: float, s_hi: float) -> tuple[np.ndarray, int]:
        """Closest path sample to ``xy`` with arc length in [s_lo, s_hi]: (point, index)."""
        a, b = self.index(s_lo), self.index(s_hi) + 1
        d = np.hypot(*(self.pts[a:b] - np.asarray(xy, float)).T)
        j = a + int(np.argmin(d))
        return self.pts[j], j

    def distance(self, xy: np.ndarray, s_lo: float, s_hi: float) -> float:
        """Distance (px) of ``xy`` to the path between arc lengths s_lo and s_hi."""
        p, _ = self.nearest(xy, s_lo, s_hi)
        return float(np.hypot(*(p - np.asarray(xy, float))))

    # -- speed profile ------------------------------------------------------------------------
    def set_profile(self, scan_speed: float, transit_speed: float, lateral_accel: float, accel: float,
                    min_speed: float, cap: np.ndarray | None = None) -> None:
        """The speed (px/s) at every sample.

        Nominal speed per kind, limited in curves by ``lateral_accel`` (px/s^2) but never under
        ``min_speed`` (a reference that stops with the surgical laser on burns one spot), at most
        ``cap`` (per sample: what the drive can do), and reached and left under ``accel`` (px/s^2):
        zero at the end and at single shots, the scan speed where a scan begins.
        """
        v = np.where(self.scan, scan_speed, transit_speed).astype(float)
        v = np.minimum(v, np.maximum(np.sqrt(lateral_accel / np.maximum(self.kappa, 1e-9)), min_speed))
        if cap is not None:
            v = np.minimum(v, np.maximum(np.asarray(cap, float), min_speed))
        # Where a scan begins, arrive at scan speed; at shots and at the end, stop.
        starts = np.flatnonzero(self.scan[1:] & ~self.scan[:-1]) + 1
        v[starts] = np.minimum(v[starts], scan_speed)
        v[self.is_shot] = 0.0
        v[-1] = 0.0
        ds = np.diff(self.s)
        # Forward (acceleration) and backward (deceleration) passes: v_{i+1}^2 <= v_i^2 + 2 a ds.
        for i in range(len(v) - 1):
            lim = np.sqrt(v[i] * v[i] + 2 * accel * ds[i])
            if v[i + 1] > lim:
                v[i + 1] = lim
        for i in range(len(v) - 2, -1, -1):
            lim = np.sqrt(v[i + 1] * v[i + 1] + 2 * accel * ds[i])
            if v[i] > lim:
                v[i] = lim
        # Never quite zero except where it must be: a reference at rest does not move off a shot.
        self.speed = np.where(self.is_shot, 0.0, np.maximum(v, min_speed))
        self.speed[-1] = 0.0

    def speed_at(self, sigma: float) -> float:
        """The profile's speed (px/s) at arc length ``sigma``."""
        return float(self.speed[self.index(sigma)])

    def advance(self, dt_s: float, share: float = 1.0) -> tuple[float, bool]:
        """Move the reference on by one period at ``share`` of the profile's speed.

        Returns (the arc length travelled, whether it stopped on a single shot it reached).
        """
        if self.sigma >= self.length:
            return 0.0, False
        i = self.index(self.sigma)
        v = self.speed[i]
        if v <= 0.0 and self.is_shot[i] and i + 1 < len(self.speed):
            # Resting on a single shot, asked to go on (its dwell is over): leave at the speed of
            # what follows, or the reference would rest on it for good.
            v = self.speed[i + 1]
        v = v * max(0.0, min(1.0, share))
        new = min(self.length, self.sigma + v * dt_s)
        ahead = self.shot_s[(self.shot_s > self.sigma + 1e-9) & (self.shot_s <= new + 1e-9)]
        on_shot = False
        if len(ahead):
            new = float(ahead[0])
            on_shot = True
        moved = new - self.sigma
        self.sigma = new
        return moved, on_shot

    def velocity(self, share: float = 1.0) -> np.ndarray:
        """The reference's velocity (px/s) at its current position, at ``share`` of the profile."""
        i = self.index(self.sigma)
        return self.tangent[i] * self.speed[i] * max(0.0, min(1.0, share))

    @property
    def here(self) -> np.ndarray:
        """The reference's current point."""
        return self.point(self.sigma)

    @property
    def done(self) -> bool:
        return self.sigma >= self.length - 1e-9
