"""Dose planning: the surgical laser's power along each scan, so that the residue is dosed evenly.

A pattern whose laser only switches cannot dose a region evenly, even with a perfect spot at one
constant speed (``benchmarks/bench_dose.py``: 68 % of the residue within ±25 % of the median
dose): where contour rings join, where the innermost ring overlaps the fill and on small regions
whose rings nearly coincide, a pixel is swept twice. So each scan carries a power share per path
point (0-1, :attr:`lasersteer.planning.plan.Segment.power`), fitted here by bounded least squares
(SciPy ``lsq_linear``) so that a spot travelling the pattern at constant speed delivers a flat dose
on the region's pixels, a share of the full-power median, with a small penalty on the profile's
slope so that a spot a fraction of a pixel off the path still meets the dose it was planned for.
The steering multiplies it with its own speed share (``ControlConfig.dose_control``), so the dose
per unit length is the planned one wherever the reference slows.

The fit is per region, on the region's own pixels (the plan's outline, not the truth); single
shots keep full power (their dose is the dwell's, set by the steering).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import PlanningError
from ..geometry import arc_length

__all__ = ["SPOT_PROFILES", "spot_irradiance", "spot_reach_px", "ideal_traversal", "plan_power", "DOSE_TARGET_SHARE", "DOSE_SMOOTHING"]

#: Spot profiles: 'top-hat' (a flat disc of diameter d: a multimode fibre's output) or 'gaussian'
#: (1/e² diameter d).
SPOT_PROFILES = ("top-hat", "gaussian")

#: The flat dose the fit aims at, as a share of the full-power median dose. Lower evens the dose a
#: little more (on scenes 200-209: 78.8 % within ±25 % at 0.6, 78.5 % at 0.8, 76.5 % at 1.0) but
#: needs a laser with more headroom for the same median dose (1/0.59 of the set power at 0.6,
#: 1/0.79 at 0.8). Chosen on scenes 200-209 (benchmarks/RESULTS.md, "Dose").
DOSE_TARGET_SHARE = 0.8
#: Weight of the slope penalty (per knot, relative to one pixel's squared dose error): chosen on
#: scenes 200-209 with a spot that wanders 0.15 px off the path.
DOSE_SMOOTHING = 0.3


def spot_irradiance(dist_px: np.ndarray, spot_diameter_px: float, profile: str = "top-hat") -> np.ndarray:
    """Irradiance at ``dist_px`` from the spot's centre, per px², for a unit power (it integrates to 1
    over the image plane). ``profile``: one of :data:`SPOT_PROFILES`."""
    if profile not in SPOT_PROFILES:
        raise PlanningError(f"unknown spot profile {profile!r}; choose one of: {', '.join(SPOT_PROFILES)}")
    r = spot_diameter_px / 2
    d = np.asarray(dist_px, float)
    if profile == "top-hat":
        return np.where(d <= r, 1.0 / (np.pi * r * r), 0.0)
    return 2.0 / (np.pi * r * r) * np.exp(-2.0 * d * d / (r * r))


def spot_reach_px(spot_diameter_px: float, profile: str) -> int:
    """How far (whole px) from the spot's centre its irradiance is worth summing: the disc's radius,
    or 1.6 radii of a Gaussian (the 1/e² radius: beyond 1.6 of it, under 0.6 % of the peak), plus one."""
    return int(np.ceil(spot_diameter_px / 2 * (1.0 if profile == "top-hat" else 1.6))) + 1


def plan_power(plan, *, profile: str = "top-hat", target_share: float = DOSE_TARGET_SHARE,
               smoothing: float = DOSE_SMOOTHING, knot_px: float = 1.0):
    """The plan with a power share (0-1) on every point of its scans, fitted for an even dose.

    Args:
        plan: a :class:`lasersteer.planning.plan.Plan`.
        profile: the spot's profile (:data:`SPOT_PROFILES`), diameter ``plan.spot_diameter_px``.
        target_share: the flat dose aimed at, as a share of the region's full-power median dose.
        smoothing: weight of the penalty on the profile's slope between knots.
        knot_px: spacing of the fitted knots along each scan (px); the points between them are
            interpolated.

    Returns a new plan (the geometry unchanged); transits and single shots carry no power.
    """
    from ..regions import rasterise_region

    if profile not in SPOT_PROFILES:
        raise PlanningError(f"unknown spot profile {profile!r}; choose one of: {', '.join(SPOT_PROFILES)}")
    if not 0.0 < target_share <= 1.0:
        raise PlanningError(f"target_share must be in (0, 1], got {target_share}")
    if smoothing < 0 or knot_px <= 0:
        raise PlanningError(f"smoothing must be >= 0 and knot_px > 0, got {smoothing}, {knot_px}")
    d = float(plan.spot_diameter_px)
    reach = spot_reach_px(d, profile)
    segments = list(plan.segments)
    for reg in plan.regions:
        idx = [i for i, s in enumerate(segments) if s.region == reg.id and s.kind == "scan" and len(s.points) > 1]
        if not idx:
            continue
        lo = np.floor(np.min(reg.contour, axis=0)).astype(int) - reach
        hi = np.ceil(np.max(reg.contour, axis=0)).astype(int) + reach
        mask = rasterise_region(reg.contour, reg.holes, (hi[1] - lo[1] + 1, hi[0] - lo[0] + 1), offset_xy=lo) > 0
        knots = [_knots(segments[i].points, knot_px) for i in idx]
        A = _dose_matrix([k[0] for k in knots], [k[1] for k in knots], mask, lo, d, profile, reach)
        shares = _fit(A, target_share, smoothing, [len(k[0]) for k in knots])
        # The fit is least squares; what is judged is the share within +-25 % of the median. Where
        # the fit would not raise that share (a Gaussian spot on smooth rings: 67.5 -> 65.4 %, the
        # boundary a fifth of the peak whatever the power), the region keeps full power.
        if _even_share(A @ np.concatenate(shares)) < _even_share(A @ np.ones(A.shape[1])):
            shares = [np.ones_like(x) for x in shares]
        for i, (kxy, ks, pts_s), x in zip(idx, knots, shares):
            segments[i] = dataclasses.replace(segments[i], power=np.clip(np.interp(pts_s, ks, x), 0.0, 1.0))
    return dataclasses.replace(plan, segments=tuple(segments))


def ideal_traversal(plan, step_px: float = 1.0) -> tuple[np.ndarray, list[str], np.ndarray]:
    """A perfect spot travelling the plan at one constant speed: spot positions (x, y px) one frame
    apart, ``step_px`` per frame; the laser per frame ('surgical' exactly on scans, one frame on a
    single shot); the power share per frame (the plan's power profile, read where the frame's sweep
    is half done, as the steering reads it; full power where it has none). For
    :func:`lasersteer.metrics.dose_map`: the dose the plan itself allows."""
    xy, laser, share = [], [], []
    for seg in plan.segments:
        p = np.asarray(seg.points, float)
        if len(p) == 1:  # a single shot: one frame on the spot
            xy.append(p)
            laser.append("surgical" if seg.kind == "scan" else "aim")
            share.append([1.0])
            continue
        c = arc_length(p)
        m = max(2, int(np.ceil(c[-1] / step_px)) + 1)
        t = np.linspace(0.0, c[-1], m)
        q = np.column_stack([np.interp(t, c, p[:, 0]), np.interp(t, c, p[:, 1])])
        xy.append(q[:-1])
        laser += ["surgical" if seg.kind == "scan" else "aim"] * (m - 1)
        # The frame's power is read where its sweep is half done (as the steering does).
        mid = 0.5 * (t[:-1] + t[1:])
        share.append(np.ones(m - 1) if seg.power is None else np.interp(mid, c, seg.power))
    xy.append(plan.segments[-1].points[-1:])
    laser.append("off")
    share.append([0.0])
    return np.vstack(xy), laser, np.concatenate(share)


def _knots(points: np.ndarray, knot_px: float):
    """Knots every ~``knot_px`` along a polyline: (knot points, knot arc lengths, the points' arc lengths)."""
    p = np.asarray(points, float)
    s = arc_length(p)
    n = max(2, int(np.ceil(s[-1] / knot_px)) + 1)
    ks = np.linspace(0.0, s[-1], n)
    kxy = np.column_stack([np.interp(ks, s, p[:, 0]), np.interp(ks, s, p[:, 1])])
    return kxy, ks, s


def _dose_matrix(knot_xy, knot_s, mask, origin, spot_diameter_px, profile, reach, substeps: int = 6):
    """Sparse (mask pixels x knots) dose of a unit power share at each knot, per px of path, the
    power interpolated linearly between knots (as the steering reads it)."""
    import scipy.sparse as sp

    h, w = mask.shape
    offs = np.arange(-reach, reach + 1)
    oy, ox = [a.ravel() for a in np.meshgrid(offs, offs, indexing="ij")]
    rows, cols, vals = [], [], []
    base = 0
    for kxy, ks in zip(knot_xy, knot_s):
        a, b = kxy[:-1], kxy[1:]
        seg = np.hypot(*(b - a).T)
        t = (np.arange(substeps) + 0.5) / substeps
        pts = (a[:, None] * (1 - t)[None, :, None] + b[:, None] * t[None, :, None]).reshape(-1, 2)
        wlen = np.repeat(seg / substeps, substeps)
        k0 = np.repeat(np.arange(len(a)), substeps) + base
        tt = np.tile(t, len(a))
        px = np.round(pts).astype(int)
        xs = px[:, 0:1] + ox[None] - origin[0]
        ys = px[:, 1:2] + oy[None] - origin[1]
        dist = np.hypot(xs + origin[0] - pts[:, 0:1], ys + origin[1] - pts[:, 1:2])
        irr = spot_irradiance(dist, spot_diameter_px, profile) * wlen[:, None]
        ok = (xs >= 0) & (xs < w) & (ys >= 0) & (ys < h) & (irr > 0)
        ok[ok] = mask[ys[ok], xs[ok]]
        r, c = np.nonzero(ok)
        pix = ys[r, c] * w + xs[r, c]
        e = irr[r, c]
        rows += [pix, pix]
        cols += [k0[r], k0[r] + 1]
        vals += [e * (1 - tt[r]), e * tt[r]]
        base += len(kxy)
    inside = np.flatnonzero(mask.ravel())
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(h * w, base))
    return A[inside]


def _even_share(dose: np.ndarray) -> float:
    """Share of the region's pixels within +-25 % of their median dose (as :func:`lasersteer.metrics.dose_stats`)."""
    med = float(np.median(dose)) if len(dose) else 0.0
    return float(np.mean(np.abs(dose - med) <= 0.25 * med)) if med > 0 else 0.0


def _fit(A, target_share: float, smoothing: float, sizes: list[int]) -> list[np.ndarray]:
    """Knot shares in [0, 1] minimising |A x - flat|² + smoothing |slope|², split per scan."""
    import scipy.sparse as sp
    from scipy.optimize import lsq_linear

    n = A.shape[1]
    full = A @ np.ones(n)
    dosed = full[full > 0]
    if not len(dosed):
        return [np.ones(k) for k in sizes]
    target = target_share * float(np.median(dosed))
    # The slope penalty joins neighbouring knots of one scan only; scaled so that ``smoothing`` is
    # relative to one pixel's squared error at the target dose.
    diffs = []
    start = 0
    for k in sizes:
        i = np.arange(start, start + k - 1)
        diffs.append(sp.csr_matrix((np.r_[np.ones(k - 1), -np.ones(k - 1)], (np.r_[i, i] - start, np.r_[i, i + 1])),
                                   shape=(k - 1, n)))
        start += k
    D = sp.vstack(diffs) * (np.sqrt(smoothing) * target)
    M = sp.vstack([A, D]).tocsr()
    b = np.r_[np.full(A.shape[0], target), np.zeros(D.shape[0])]
    # The trust-region solver with LSMR: its iterations are bounded (BVLS, an active-set method,
    # cycled for minutes on an unsmoothed fit).
    x = lsq_linear(M, b, bounds=(0.0, 1.0), lsmr_tol="auto", max_iter=300).x
    return np.split(x, np.cumsum(sizes)[:-1])
