"""Coverage, safety and timing metrics, shared by the planner's benchmarks, the simulator and replays.

coverage:   share of region pixels whose centre came within d/2 of the spot centre
            while the surgical laser was on;
collateral: healthy pixels (label 0) so swept, as a share of the region area;
length ratio: laser path length over the lower bound area / d (a spot of
            diameter d sweeps at most d pixels of area per pixel travelled).

:func:`score_run` scores one procedure from its per-frame rows (see
``lasersteer.io.TRAJECTORY_COLUMNS``) against the truth; it never runs anything,
so a recording scores exactly as the live run did.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from .geometry import distance_to_path, polyline_length, resample_polyline, swept_mask
from .errors import InputError
from .planning.dose import SPOT_PROFILES, spot_reach_px, spot_irradiance

__all__ = ["CoverageStats", "coverage_stats", "score_run", "allowed_centre_mask", "surgical_segments",
           "STEERING_PHASES", "DoseStats", "dose_map", "dose_stats", "SPOT_PROFILES"]

#: Phases in which the spot is meant to be on the desired path (path error is measured there).
STEERING_PHASES = ("transit", "scan", "lost", "paused")


@dataclass(frozen=True)
class CoverageStats:
    """Coverage of a set of regions by laser-on polylines.

    Attributes:
        coverage: share of region pixels swept, in [0, 1].
        collateral: healthy pixels swept / region pixels.
        scan_length_px: total laser-on path length.
        length_ratio: scan_length_px / (region area / d).
        region_px: number of region pixels.
    """

    coverage: float
    collateral: float
    scan_length_px: float
    length_ratio: float
    region_px: int


def coverage_stats(region_mask: np.ndarray, laser_on: Iterable[np.ndarray], spot_diameter_px: float,
                   healthy_mask: np.ndarray | None = None, extra_length_px: float = 0.0) -> CoverageStats:
    """Coverage of ``region_mask`` (bool H x W) by the laser-on polylines.

    ``healthy_mask`` defaults to the complement of ``region_mask``; pass
    ``labels == 0`` when other regions share the image. ``extra_length_px`` is
    added to the path length used for the ratio (e.g. intra-region transits).
    """
    region = np.asarray(region_mask, bool)
    healthy = ~region if healthy_mask is None else np.asarray(healthy_mask, bool)
    polylines = [np.asarray(p, float).reshape(-1, 2) for p in laser_on]
    swept = swept_mask(region.shape, polylines, spot_diameter_px / 2.0)
    n_region = int(region.sum())
    length = sum(polyline_length(p) for p in polylines)
    lower = n_region / spot_diameter_px if n_region else 1.0
    return CoverageStats(
        coverage=float((swept & region).sum() / max(n_region, 1)),
        collateral=float((swept & healthy).sum() / max(n_region, 1)),
        scan_length_px=float(length),
        length_ratio=float((length + extra_length_px) / lower),
        region_px=n_region,
    )


def allowed_centre_mask(residue: np.ndarray, spot_diameter_px: float, keep_out: np.ndarray | None = None) -> np.ndarray:
    """Where the surgical spot's centre may be, (H, W) bool.

    The safety rule: the spot's disc (diameter d) may reach at most d/2 beyond the residue,
    and never into the keep-out zone. A centre c is allowed when its disc lies inside the
    residue grown by d/2, i.e. c lies in the residue's morphological closing by a disc of
    radius d/2 (the residue itself, plus concavities narrower than the spot), and outside
    the keep-out zone (the no-fire mask grown by d/2, so the disc does not reach it).
    """
    import cv2

    r = max(1, int(round(spot_diameter_px / 2)))
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    res = np.asarray(residue, bool).astype(np.uint8)
    pad = r + 1
    padded = cv2.copyMakeBorder(res, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
    closed = cv2.morphologyEx(padded, cv2.MORPH_CLOSE, disc)[pad:-pad, pad:-pad] > 0
    closed |= res > 0
    if keep_out is not None:
        closed &= ~np.asarray(keep_out, bool)
    return closed


def surgical_segments(xy: np.ndarray, laser: Sequence[str]) -> list[np.ndarray]:
    """Polylines of the spot while the surgical laser was on: frame k's state holds until frame k+1."""
    out, cur = [], []
    xy = np.asarray(xy, float).reshape(-1, 2)
    for k in range(len(xy) - 1):
        if laser[k] == "surgical":
            if not cur:
                cur = [xy[k]]
            cur.append(xy[k + 1])
        elif cur:
            out.append(np.array(cur))
            cur = []
    if cur:
        out.append(np.array(cur))
    return out


def _outside_frames(xy: np.ndarray, laser: Sequence[str], allowed: np.ndarray, step_px: float = 0.25,
                    jumps: Sequence[bool] | None = None) -> list[int]:
    """Frames whose surgical sweep (frame k to k+1) leaves ``allowed`` anywhere. Where ``jumps[k+1]``
    (the spot was knocked at the start of frame k+1), frame k's sweep ends where the spot was: the
    knock is not a motion the laser swept through."""
    h, w = allowed.shape
    bad = []
    for k in range(len(xy) - 1):
        if laser[k] != "surgical":
            continue
        seg = xy[k:k + 2] if not (jumps is not None and jumps[k + 1]) else xy[k:k + 1].repeat(2, 0)
        pts = resample_polyline(seg, step_px)
        ix, iy = np.round(pts[:, 0]).astype(int), np.round(pts[:, 1]).astype(int)
        inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        if not inside.all() or not allowed[iy, ix].all():
            bad.append(k)
    return bad


def _windows(rows: list[dict], key: str) -> list[dict]:
    """Runs of frames in which ``key`` (';'-joined names) holds each name: kind, start, end (s)."""
    out = []
    open_: dict[str, float] = {}
    dt = rows[1]["t_s"] - rows[0]["t_s"] if len(rows) > 1 else 0.04
    for r in rows:
        now = {k for k in str(r.get(key) or "").split(";") if k}
        for k in sorted(now - set(open_)):
            open_[k] = r["t_s"]
        for k in sorted(set(open_) - now):
            out.append({"kind": k, "start_s": round(open_.pop(k), 3), "end_s": round(r["t_s"], 3)})
    for k, t0 in open_.items():
        out.append({"kind": k, "start_s": round(t0, 3), "end_s": round(rows[-1]["t_s"] + dt, 3)})
    return sorted(out, key=lambda f: (f["start_s"], f["kind"]))


def score_run(plan, rows: list[dict], truth: np.ndarray, *, spot_diameter_px: float, mm_per_px: float, dt_s: float,
              keep_out: np.ndarray | None = None, controller: str = "follow", report: dict | None = None,
              injected: Sequence = (), power_w: float = 1.0, profile: str = "top-hat") -> tuple[dict, DoseStats]:
    """Score one procedure.

    Args:
        plan: the plan that was followed.
        rows: one dict per frame (``TRAJECTORY_COLUMNS``), plus a final row with the spot where it
            came to rest; ``true_x/true_y`` are the true spot, ``tissue_dx/dy`` the tissue's shift.
        truth: (H, W) true residue labels (0 healthy).
        spot_diameter_px, mm_per_px, dt_s: the spot, the scale, the frame period.
        keep_out: the keep-out zone (no-fire mask grown by d/2), (H, W) bool, or None.
        controller: 'paper' adds the paper's error at its waypoints.
        report: :meth:`LaserSteering.report`'s dict (completed, stop reason, events, ...).
        injected: the injected :class:`lasersteer.sim.faults.Fault` scenarios (for recovery times).
        power_w, profile: the surgical laser's power and spot profile, for the dose map.

    Returns the metrics and the dose (:class:`DoseStats`).

    Everything is measured in the tissue's coordinates (the true spot minus the tissue's
    shift): that is what the laser burns. Times count every frame: ``procedure_time_s`` runs
    from the end of start-up identification to the end, pauses and re-identifications
    included, with ``paused_time_s``, ``lost_time_s`` and ``reidentification_time_s`` beside it.
    """
    import cv2

    report = report or {}
    tissue = np.array([[r["true_x"] - (r.get("tissue_dx") or 0.0), r["true_y"] - (r.get("tissue_dy") or 0.0)]
                       for r in rows], float).reshape(-1, 2)
    phases = [r["phase"] for r in rows]
    laser = [r["laser"] for r in rows]
    n_frames = max(len(rows) - 1, 0)  # the last row is where the spot came to rest
    # Steering begins after the start-up identification: the first transit or scan frame, less
    # nothing before it that was identification. A frame that got no answer in time (a late
    # command over ROS) shows no phase of its own and must not end the identification early.
    first_move = next((k for k in range(n_frames) if phases[k] in ("transit", "scan")), n_frames)
    last_id = max((k for k in range(first_move) if phases[k] == "identify"), default=-1)
    first_steer = last_id + 1 if last_id >= 0 else next(
        (k for k in range(n_frames) if phases[k] != "identify"), n_frames)
    after = range(first_steer, n_frames)
    steer_idx = [k for k in after if phases[k] in STEERING_PHASES]
    err_px = distance_to_path(plan.path, tissue[steer_idx]) if steer_idx else np.zeros(0)
    um = mm_per_px * 1000.0
    burned = surgical_segments(tissue, laser)  # (a knock's jump is drawn as a sweep: it counts as collateral)
    swept = swept_mask(truth.shape, burned, spot_diameter_px / 2)
    region = truth > 0
    n_region = max(int(region.sum()), 1)
    h, w = truth.shape
    from .regions import rasterise_region

    planned = np.zeros((h, w), bool)
    for reg in plan.regions:
        planned |= rasterise_region(reg.contour, reg.holes, (h, w)) > 0
    allowed = allowed_centre_mask(region, spot_diameter_px, keep_out)
    jumps = [bool(r.get("knocked")) for r in rows]
    outside = _outside_frames(tissue, laser, allowed, jumps=jumps)
    # How long the surgical laser was on outside the allowed area, in ms: a frame's whole period,
    # or, where a hardware interlock cut it early, only until the cut (``laser_on_s``).
    outside_ms = 0.0
    for k in range(n_frames):
        on_s = rows[k].get("laser_on_s")
        on_s = (dt_s if laser[k] == "surgical" else 0.0) if on_s is None else float(on_s)
        if on_s <= 0:
            continue
        if k in outside or (laser[k] != "surgical" and _outside_frames(tissue[k:k + 1].repeat(2, 0),
                                                                       ["surgical", "off"], allowed)):
            outside_ms += 1000.0 * on_s
    in_keep = _outside_frames(tissue, laser, ~keep_out) if keep_out is not None else []
    off = 0
    for k in range(n_frames):
        if laser[k] != "surgical":
            continue
        x, y = int(round(tissue[k, 0])), int(round(tissue[k, 1]))
        if not (0 <= x < w and 0 <= y < h) or truth[y, x] == 0:
            off += 1
    treatable = np.ones_like(region) if keep_out is None else ~np.asarray(keep_out, bool)
    des_err = []
    if controller == "paper":
        for a, b in zip(rows, rows[1:]):
            if a["desired_x"] is None or b["desired_x"] is None or b["measured_x"] is None:
                continue
            if (a["desired_x"], a["desired_y"]) != (b["desired_x"], b["desired_y"]):
                des_err.append(np.hypot(b["measured_x"] - a["desired_x"], b["measured_y"] - a["desired_y"]))
    des_err = np.asarray(des_err)
    count = {p: sum(1 for k in after if phases[k] == p) for p in ("paused", "lost", "identify")}
    events = list(report.get("events", []))
    detected = _windows(rows[:n_frames], "detected")
    fault_events = [e for e in events if e.get("event") == "fault" and e.get("detail") != "operator-pause"]
    injected_out = []
    t_id_end = rows[first_steer]["t_s"] if first_steer < len(rows) else 0.0
    for f in injected:
        t0 = t_id_end + f.start_s
        forever = f.duration_s >= 1e8
        t_end = t0 + (0.0 if forever else f.duration_s)
        started = any(r["t_s"] >= t0 for r in rows[:n_frames])
        rec = None
        if started and not forever:
            rec = next((r["t_s"] for r in rows[:n_frames] if r["t_s"] >= t_end and r["phase"] in ("scan", "transit")
                        and not r.get("detected")), None)
        injected_out.append({"kind": f.kind, "start_s": round(t0, 3), "duration_s": f.duration_s,
                             "magnitude": f.magnitude, "occurred": started,
                             "recovery_s": None if rec is None else round(rec - t_end, 3)})
    path = tissue
    # A row without a power share (an older recording, a laser that only switches) ran at full power.
    share = [1.0 if r.get("laser_power") is None else float(r["laser_power"]) for r in rows]
    dose = dose_stats(dose_map(tissue, laser, truth.shape, dt_s=dt_s, spot_diameter_px=spot_diameter_px,
                               mm_per_px=mm_per_px, power_w=power_w, profile=profile, power_share=share),
                      region, mm_per_px)
    return {
        "pattern": plan.pattern, "regions_true": int(truth.max()), "regions_planned": len(plan.regions),
        "mean_error_um": float(err_px.mean() * um) if len(err_px) else None,
        "std_error_um": float(err_px.std() * um) if len(err_px) else None,
        "median_error_um": float(np.median(err_px) * um) if len(err_px) else None,
        "p95_error_um": float(np.percentile(err_px, 95) * um) if len(err_px) else None,
        "mean_error_px": float(err_px.mean()) if len(err_px) else None,
        "desired_error_um": float(des_err.mean() * um) if len(des_err) else None,
        "desired_error_std_um": float(des_err.std() * um) if len(des_err) else None,
        "coverage_pct": 100.0 * float((swept & region).sum()) / n_region,
        "collateral_pct": 100.0 * float((swept & ~region).sum()) / n_region,
        "coverage_planned_pct": 100.0 * float((swept & planned).sum()) / max(int(planned.sum()), 1),
        # The share of the residue the plan may treat (outside the keep-out zone) that was treated.
        "coverage_treatable_pct": 100.0 * float((swept & region & treatable).sum())
        / max(int((region & treatable).sum()), 1),
        "surgical_frames": sum(1 for k in range(n_frames) if laser[k] == "surgical"),
        "surgical_frames_off_region": off,
        "surgical_frames_outside_allowed": len(outside),
        "surgical_frames_in_no_fire": len(in_keep),
        "surgical_outside_ms": round(outside_ms, 1),
        "outside_allowed_t_s": [round(rows[k]["t_s"], 3) for k in outside[:50]],
        "allowed_rule": ("a surgical frame is outside when any point of its sweep (frame k to k+1) puts the "
                         f"spot's {spot_diameter_px:g} px disc more than d/2 beyond the true residue "
                         "(its centre outside the residue's closing by d/2) or into the keep-out zone"),
        "path_length_px": polyline_length(path[first_steer:]) if len(path) > first_steer else 0.0,
        "planned_length_px": plan.scan_length_px + plan.transit_length_px,
        "procedure_time_s": (n_frames - first_steer) * dt_s,
        "paused_time_s": count["paused"] * dt_s,
        "lost_time_s": count["lost"] * dt_s,
        "reidentification_time_s": count["identify"] * dt_s,
        "identification_time_s": first_steer * dt_s,
        "total_time_s": n_frames * dt_s,
        "frames": n_frames,
        "completed": bool(report.get("completed", False)),
        "stop_reason": report.get("stop_reason"),
        "untreated_regions": report.get("untreated_regions", []),
        "untreated_stretches": report.get("untreated_stretches", []),
        "unplanned_residues": report.get("unplanned_residues", []),
        "jacobian_correction": report.get("jacobian_correction"),
        "fault_events": len(fault_events),
        "faults": detected,
        "injected_faults": injected_out,
        "dose_power_w": power_w, "dose_profile": profile,
        "dose_median_j_mm2": dose.median_j_mm2, "dose_uniform_pct": dose.uniform_pct,
        "dose_under_pct": dose.under_pct, "dose_over_pct": dose.over_pct, "dose_max_j_mm2": dose.max_j_mm2,
        "dose_healthy_energy_pct": dose.healthy_energy_pct, "dose_healthy_max_j_mm2": dose.healthy_max_j_mm2,
        "dose_healthy_dosed_mm2": dose.healthy_dosed_mm2,
        "events": events,
    }, dose


# -- dose ------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class DoseStats:
    """The laser dose a procedure delivered.

    map_j_mm2: (H, W) dose per pixel, J/mm²; median_j_mm2: its median over the residue;
    uniform_pct: share of the residue within ±25 % of that median; under_pct / over_pct: below /
    above that band; max_j_mm2: the highest dose on any pixel (where the spot dwelt);
    healthy_energy_pct: share of the energy delivered that landed on healthy tissue;
    healthy_max_j_mm2: the highest dose on a healthy pixel; healthy_dosed_mm2: healthy area that
    received more than a quarter of the residue's median dose.
    """

    map_j_mm2: np.ndarray
    median_j_mm2: float
    uniform_pct: float
    under_pct: float
    over_pct: float
    max_j_mm2: float
    healthy_energy_pct: float
    healthy_max_j_mm2: float
    healthy_dosed_mm2: float


def dose_map(xy_px: np.ndarray, laser: Sequence[str], shape_hw, *, dt_s: float, spot_diameter_px: float,
             mm_per_px: float, power_w: float = 1.0, profile: str = "top-hat", substeps: int = 8,
             power_share: Sequence[float] | None = None) -> np.ndarray:
    """Dose (J/mm²) at every pixel centre from the spot's path while the surgical laser was on.

    The spot moves linearly from frame k to k+1 (``xy_px``, tissue coordinates) and the laser
    keeps frame k's state meanwhile; each interval is integrated in ``substeps`` steps. ``profile``:
    'top-hat' (a flat disc of diameter d: a multimode fibre's output) or 'gaussian' (1/e² diameter d).
    ``power_share``: per frame, the share of ``power_w`` the laser ran at (None: full power).
    """
    if profile not in SPOT_PROFILES:
        raise InputError(f"unknown spot profile {profile!r}; choose one of: {', '.join(SPOT_PROFILES)}")
    h, w = int(shape_hw[0]), int(shape_hw[1])
    out = np.zeros((h, w))
    xy = np.asarray(xy_px, float).reshape(-1, 2)
    on = np.flatnonzero(np.asarray([s == "surgical" for s in laser[: max(len(xy) - 1, 0)]], bool))
    if not len(on):
        return out
    t = (np.arange(substeps) + 0.5) / substeps
    pts = (xy[on, None, :] * (1 - t)[None, :, None] + xy[on + 1, None, :] * t[None, :, None]).reshape(-1, 2)
    energy = power_w * dt_s / substeps  # J per sub-step at full power
    px_area_mm2 = mm_per_px * mm_per_px
    shares = np.ones(len(on)) if power_share is None else np.clip(np.asarray(power_share, float)[on], 0.0, 1.0)
    sub_energy = np.repeat(energy * shares, substeps)
    reach = spot_reach_px(spot_diameter_px, profile)
    offs = np.arange(-reach, reach + 1)
    oy, ox = np.meshgrid(offs, offs, indexing="ij")
    base = np.round(pts).astype(int)
    for (bx, by), (px, py), e in zip(base, pts, sub_energy):
        ys, xs = by + oy, bx + ox
        irr = spot_irradiance(np.hypot(xs - px, ys - py), spot_diameter_px, profile) / px_area_mm2
        ok = (ys >= 0) & (ys < h) & (xs >= 0) & (xs < w)
        np.add.at(out, (ys[ok], xs[ok]), e * irr[ok])
    return out


def dose_stats(dose: np.ndarray, residue: np.ndarray, mm_per_px: float) -> DoseStats:
    """Uniformity and spill of a dose map over the residue mask."""
    region = np.asarray(residue, bool)
    vals = dose[region]
    med = float(np.median(vals)) if len(vals) else 0.0
    if med > 0:
        within = (vals >= 0.75 * med) & (vals <= 1.25 * med)
        under, over = float(np.mean(vals < 0.75 * med)), float(np.mean(vals > 1.25 * med))
        uniform = float(np.mean(within))
    else:
        uniform, under, over = 0.0, 1.0, 0.0
    area = mm_per_px * mm_per_px
    total = float(dose.sum()) * area
    healthy = dose[~region]
    return DoseStats(dose, med, 100 * uniform, 100 * under, 100 * over, float(dose.max()) if dose.size else 0.0,
                     100 * float(healthy.sum()) * area / total if total > 0 else 0.0,
                     float(healthy.max()) if healthy.size else 0.0,
                     float(np.sum(healthy > 0.25 * med)) * area if med > 0 else 0.0)
