"""The closed loop: synthetic endoscope -> vision -> controller -> simulated robot, and its metrics.

Every frame is rendered by :mod:`lasersteer.sim.endoscope` and goes through the
real vision pipeline (the plan is made from the first frame by detection, the
spot is measured in every frame); the controller never reads the simulator's
ground truth. The truth is used only to score the run.

Metrics (per run):
* path error: distance of the true spot to the desired path (the plan's whole
  polyline), every frame after start-up identification, in micrometres;
* desired-position error (our reading of the paper's Table 1): distance of the
  measured spot (what the paper's system could log) to the desired position at the
  moments its law declares a waypoint reached, under its 1 px threshold, hence the
  paper's ~86 um; the true spot is a frame further on by then. The follower has
  no waypoints, so for it this is None and the path error is the comparable figure;
* coverage: share of true residue pixels within d/2 of the true spot's path
  while the surgical laser was on (the spot sweeps the segment between frames);
* coverage of the planned regions: the same share of the pixels of the regions the
  plan treats (the detected ones, unless planned on the truth): the paper's
  definition (§IV-C, "overlap of all positions of the laser spot over the total surface
  of the treated region"), which separates the control from the detection's misses;
* collateral: healthy pixels so swept, as a share of residue area;
* surgical frames off-residue: frames where the surgical laser fired with the true
  spot centre on a healthy pixel (strict: the detected outlines overshoot by a fraction
  of a pixel, so detection-planned runs score a few);
* surgical frames outside the allowed area: the true spot centre further than d/2
  from every true residue pixel, or in the keep-out zone (the safety invariant: 0);
* everything in the tissue's coordinates (the true spot minus the tissue's shift);
* path length, procedure time, simulation speed.
"""

from __future__ import annotations

import csv
import io
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from ..control.servo import ControlConfig, LaserSteering
from ..geometry import distance_to_path, polyline_length, swept_mask
from ..planning.plan import Plan, plan_scan
from ..planning.regions import rasterise_region
from .endoscope import make_scene
from .faults import FaultInjector
from .plant import Plant, PlantConfig

__all__ = ["SimConfig", "RunResult", "simulate", "write_run", "TRAJECTORY_COLUMNS"]

TRAJECTORY_COLUMNS = ("t_s", "frame", "phase", "region", "desired_x", "desired_y", "measured_x", "measured_y",
                      "true_x", "true_y", "laser", "tissue_dx", "tissue_dy", "injected", "detected")


@dataclass(frozen=True)
class SimConfig:
    """One simulated procedure.

    pattern None: the paper's sinusoid for controller 'paper', 'contour' otherwise.
    jacobian: 'model' (from the robot and camera model) or 'estimated' (identified, then Broyden).
    regions_from: 'detection' (the real pipeline, the default) or 'truth', an ablation
        that plans on the scene's true labels to separate control errors from vision errors.
    overlap: share of d by which neighbouring passes overlap in the plan (room for tracking error).
    edge_offset_px: the outer pass runs this much closer than d/2 to the outline, to absorb
        tracking error (coverage up, collateral up; chosen on seeds 200-209 with
        ``benchmarks/sweep_closed_loop.py``, see benchmarks/RESULTS.md).
    compensate: give the follower the wires' calibrated backlash
        and friction (the paper's law never uses them). Model Jacobian only: with the
        estimated Jacobian nothing is calibrated, the identification measures the play.
    faults: :class:`lasersteer.sim.faults.Fault` scenarios to inject (the controller is not told).
    no_fire: give the planner and the gate a synthetic no-fire zone (a band across one residue).
    tracking: track the tissue and the regions (needed to follow tissue shift).
    """

    seed: int = 0
    n_regions: int = 4
    controller: str = "follow"
    pattern: str | None = None
    jacobian: str = "model"
    plant: PlantConfig = field(default_factory=PlantConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    spot_diameter_px: float = 5.0
    region_radius_px: tuple[float, float] = (10.0, 24.0)
    max_time_s: float = 900.0
    arm_weight: float = 200.0
    arm_hold_gain: float = 1.0
    regions_from: str = "detection"
    overlap: float = 0.25
    compensate: bool = True
    edge_offset_px: float = 0.25
    faults: tuple = ()
    no_fire: bool = False
    tracking: bool = True


@dataclass(frozen=True, eq=False)
class RunResult:
    """A finished run: its plan, per-frame trajectory, metrics and the scene's truth."""

    config: SimConfig
    plan: Plan
    trajectory: list[dict]
    metrics: dict
    labels: np.ndarray
    first_frame: np.ndarray
    frames: list[np.ndarray] | None = None


def _burned(rows: list[dict]) -> list[np.ndarray]:
    """Polylines of the true spot while the surgical laser was on (frame k's segment to k+1)."""
    out, cur = [], []
    for a, b in zip(rows, rows[1:]):
        if a["laser"] == "surgical":
            if not cur:
                cur = [(a["true_x"], a["true_y"])]
            cur.append((b["true_x"], b["true_y"]))
        elif cur:
            out.append(np.array(cur))
            cur = []
    if cur:
        out.append(np.array(cur))
    return out


def _no_fire_mask(truth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A synthetic no-fire zone: an 8 px wide, 160 px long band (a nerve, say) across one residue."""
    import cv2

    h, w = truth.shape
    rid = int(rng.integers(1, int(truth.max()) + 1))
    ys, xs = np.nonzero(truth == rid)
    c = np.array([xs.mean(), ys.mean()]) + rng.normal(0, 3, 2)
    ang = rng.uniform(0, np.pi)
    d = np.array([np.cos(ang), np.sin(ang)]) * 80.0
    m = np.zeros((h, w), np.uint8)
    cv2.line(m, tuple(int(v) for v in c - d), tuple(int(v) for v in c + d), 1, 8)
    return m > 0


def simulate(config: SimConfig = SimConfig(), progress: Callable[[float], None] | None = None,
             keep_frames: bool = False) -> RunResult:
    """Run one procedure; ``progress(fraction)`` is called as the path is done."""
    wall0 = time.perf_counter()
    pc = config.plant
    scene = make_scene(config.seed, n_regions=config.n_regions, size_wh=pc.size_wh,
                       radius_px=config.region_radius_px, spot_diameter_px=config.spot_diameter_px,
                       noise_sigma=pc.noise_sigma)
    plant = Plant(pc)
    rng = np.random.default_rng(config.seed + 7919)
    truth = scene.labels
    dt = pc.dt_s
    history = [plant.spot_px().copy()]
    offsets = [np.zeros(2)]
    first = scene.render(history[-1], laser="aim", rng=rng)
    pattern = config.pattern or ("sinusoid" if config.controller == "paper" else "contour")
    no_fire = _no_fire_mask(truth, np.random.default_rng(config.seed + 31)) if config.no_fire else None
    plan = plan_scan(first.image, labels=truth if config.regions_from == "truth" else None,
                     spot_diameter_px=config.spot_diameter_px, mm_per_px=pc.mm_per_px, pattern=pattern,
                     overlap=config.overlap, edge_offset_px=config.edge_offset_px, no_fire=no_fire,
                     small_regions="treat")  # slivers a no-fire zone cuts off are treated too
    q_rest = plant.q[:7].copy()
    jac_cache: dict = {}

    def model_jacobian():
        # The model Jacobian changes slowly along the path: refresh it every few frames.
        k = len(history) // 4
        if jac_cache.get("k") != k:
            jac_cache["k"], jac_cache["J"] = k, plant.image_jacobian(np.concatenate([plant.q[:7], plant.motor]))
        return jac_cache["J"]

    jac = model_jacobian if config.jacobian == "model" else None
    # The camera's latency is a known property of the set-up, like its frame rate.
    control = replace(config.control, latency_frames=pc.latency_frames)
    if config.compensate and control.backlash is None and config.jacobian == "model":
        # A calibrated platform knows its wires' play and friction too. Without the model, the
        # controller is told nothing: its start-up identification measures the play itself.
        control = replace(control, backlash=(0.0,) * 7 + (pc.backlash_rad,) * 2,
                          stiction=(0.0,) * 7 + (pc.stiction_rad_s,) * 2)
    steer = LaserSteering(plan, dt=dt, n_actuators=9, jacobian=jac, controller=config.controller,
                          weights=np.r_[np.full(7, config.arm_weight), 1.0, 1.0], config=control,
                          tracking=config.tracking)
    inject = FaultInjector(config.faults, plant, np.random.default_rng(config.seed + 104729))
    rows: list[dict] = []
    frames = [] if keep_frames else None
    laser = "aim"
    n_max = int(config.max_time_s / dt)
    id_frames = 0
    t_id_end: float | None = None if config.jacobian == "estimated" else 0.0
    for k in range(n_max):
        t_f = None if t_id_end is None else k * dt - t_id_end
        inject.plant_events(t_f, steer)
        offsets.append(inject.tissue_offset(t_f))
        true = plant.spot_px().copy()
        history.append(true)
        lag = pc.latency_frames + inject.extra_latency(t_f)
        i = max(0, len(history) - 1 - lag)
        shown_laser = laser if laser != "off" else "aim"
        frame = scene.render(history[i], laser="off" if inject.bleeding(t_f) else shown_laser, offset_px=offsets[i],
                             rng=rng)
        image = inject.camera(frame, t_f, scene, history[i], shown_laser)
        secondary = np.zeros(9)
        secondary[:7] = -config.arm_hold_gain * (plant.q[:7] - q_rest)
        cmd = steer.step(image, secondary=secondary, stamp_s=(i - 1) * dt)
        if cmd.phase == "identify":
            id_frames += 1
        elif t_id_end is None:
            t_id_end = k * dt
        rows.append({
            "t_s": k * dt, "frame": k, "phase": cmd.phase, "region": cmd.region,
            "desired_x": None if cmd.desired_px is None else cmd.desired_px[0],
            "desired_y": None if cmd.desired_px is None else cmd.desired_px[1],
            "measured_x": None if cmd.measured_px is None else cmd.measured_px[0],
            "measured_y": None if cmd.measured_px is None else cmd.measured_px[1],
            "true_x": float(true[0]), "true_y": float(true[1]), "laser": cmd.laser,
            "tissue_dx": float(offsets[-1][0]), "tissue_dy": float(offsets[-1][1]),
            "injected": ";".join(f.kind for f in inject.active(t_f)), "detected": ";".join(cmd.faults),
        })
        if frames is not None:
            frames.append(frame.image if image is None else image)
        laser = cmd.laser
        plant.apply(cmd.velocity, dt)
        if progress is not None and k % 25 == 0:
            progress(steer.progress)
        if cmd.done:
            break
    end = plant.spot_px()
    rows.append({**rows[-1], "t_s": len(rows) * dt, "frame": len(rows), "true_x": float(end[0]),
                 "true_y": float(end[1]), "laser": "off", "phase": "done" if not steer.stop_reason else "stopped"})
    wall = time.perf_counter() - wall0
    report = steer.report()
    if not steer.done:
        report = {**report, "stop_reason": f"time limit of {config.max_time_s:.0f} s reached"}
    metrics = _metrics(config, plan, rows, truth, id_frames, wall, report, no_fire, t_id_end)
    return RunResult(config, plan, rows, metrics, truth, first.image, frames)


def steering_rows(rows: list[dict]) -> list[dict]:
    """The frames in which the spot was being steered along the plan (not identification, not done)."""
    return [r for r in rows if r["phase"] in ("transit", "scan", "lost")]


def _tissue_xy(r: dict) -> tuple[float, float]:
    """The true spot in the tissue's (first frame's) coordinates: what it burns."""
    return r["true_x"] - r.get("tissue_dx", 0.0), r["true_y"] - r.get("tissue_dy", 0.0)


#: Allowed area for the surgical laser in the fault matrix: within d/2 of a true residue pixel
#: (the margin the safety brief allows), and never in the keep-out zone.
def allowed_margin_px(spot_diameter_px: float) -> float:
    return spot_diameter_px / 2


def _metrics(config: SimConfig, plan: Plan, rows, truth, id_frames: int, wall_s: float, report: dict,
             no_fire, t_id_end) -> dict:
    import cv2

    pc = config.plant
    dt = pc.dt_s
    steer_rows = steering_rows(rows)
    err_px = distance_to_path(plan.path, [list(_tissue_xy(r)) for r in steer_rows]) if steer_rows else np.zeros(0)
    um = pc.mm_per_px * 1000.0
    burned = _burned([{**r, "true_x": _tissue_xy(r)[0], "true_y": _tissue_xy(r)[1]} for r in rows])
    swept = swept_mask(truth.shape, burned, config.spot_diameter_px / 2)
    region = truth > 0
    n_region = max(int(region.sum()), 1)
    h, w = truth.shape
    planned = np.zeros((h, w), bool)
    for reg in plan.regions:
        planned |= rasterise_region(reg.contour, reg.holes, (h, w)) > 0
    # Distance of every pixel to the nearest residue pixel, for the allowed-area count.
    dist = cv2.distanceTransform((~region).astype(np.uint8), cv2.DIST_L2, 5)
    keep = None
    if no_fire is not None:
        from ..planning.zones import keep_out_mask

        keep = keep_out_mask(no_fire, config.spot_diameter_px)
    margin = allowed_margin_px(config.spot_diameter_px)
    treatable = np.ones_like(region) if keep is None else ~keep
    off = outside = in_no_fire = 0
    for r in rows:
        if r["laser"] != "surgical":
            continue
        tx, ty = _tissue_xy(r)
        x, y = int(round(tx)), int(round(ty))
        inside = 0 <= x < w and 0 <= y < h
        if not inside or truth[y, x] == 0:
            off += 1
        bad_zone = inside and keep is not None and keep[y, x]
        in_no_fire += int(bool(bad_zone))
        if not inside or dist[y, x] > margin or bad_zone:
            outside += 1
    path = np.array([[r["true_x"], r["true_y"]] for r in rows])
    des_err = []
    if config.controller == "paper":
        for a, b in zip(rows, rows[1:]):
            if a["desired_x"] is None or b["desired_x"] is None or b["measured_x"] is None:
                continue
            if (a["desired_x"], a["desired_y"]) != (b["desired_x"], b["desired_y"]):
                des_err.append(np.hypot(b["measured_x"] - a["desired_x"], b["measured_y"] - a["desired_y"]))
    des_err = np.asarray(des_err)
    procedure_s = len(steer_rows) * dt
    faults = []
    for f in config.faults:
        t0 = (t_id_end or 0.0) + f.start_s
        t_end = t0 + (f.duration_s if f.duration_s < 1e8 else 0.0)
        after = [r for r in rows if r["t_s"] >= t_end]
        recovered = next((r["t_s"] for r in after if r["phase"] in ("scan", "transit") and not r["detected"]), None)
        started = any(r["t_s"] >= t0 for r in rows)
        if f.duration_s >= 1e8:
            recovered = None  # a fault that never ends cannot be recovered from
        faults.append({"kind": f.kind, "start_s": round(t0, 3), "duration_s": f.duration_s, "magnitude": f.magnitude,
                       "occurred": started,
                       "recovery_s": None if recovered is None or not started else round(recovered - t_end, 3)})
    return {
        "seed": config.seed, "controller": config.controller, "jacobian": config.jacobian,
        "regions_from": config.regions_from,
        "pattern": plan.pattern, "regions_true": int(truth.max()), "regions_planned": len(plan.regions),
        "mean_error_um": float(err_px.mean() * um) if len(err_px) else None,
        "std_error_um": float(err_px.std() * um) if len(err_px) else None,
        "mean_error_px": float(err_px.mean()) if len(err_px) else None,
        "desired_error_um": float(des_err.mean() * um) if len(des_err) else None,
        "desired_error_std_um": float(des_err.std() * um) if len(des_err) else None,
        "coverage_pct": 100.0 * float((swept & region).sum()) / n_region,
        "collateral_pct": 100.0 * float((swept & ~region).sum()) / n_region,
        "coverage_planned_pct": 100.0 * float((swept & planned).sum()) / max(int(planned.sum()), 1),
        # The share of the residue the plan may treat (outside the keep-out zone) that was treated.
        "coverage_treatable_pct": 100.0 * float((swept & region & treatable).sum()) / max(int((region & treatable).sum()), 1),
        "surgical_frames": sum(r["laser"] == "surgical" for r in rows),
        "surgical_frames_off_region": off,
        "surgical_frames_outside_allowed": outside,
        "surgical_frames_in_no_fire": in_no_fire,
        "allowed_margin_px": margin,
        "path_length_px": polyline_length(path),
        "planned_length_px": plan.scan_length_px + plan.transit_length_px,
        "procedure_time_s": procedure_s,
        "identification_time_s": id_frames * dt,
        "frames": len(rows) - 1,
        "completed": bool(report["completed"]),
        "stop_reason": report["stop_reason"],
        "untreated_regions": report["untreated_regions"],
        "faults": faults,
        "events": report["events"],
        "identified_backlash_rad": report.get("identified_backlash"),
        "sim_wall_s": wall_s,
        "realtime_factor": (len(rows) - 1) * dt / max(wall_s, 1e-9),
    }


def write_run(result: RunResult, out_dir: str | Path, video: bool = False) -> dict[str, Path]:
    """Write metrics.json, trajectory.csv, plan.json, labels.png, overlay.png, error.png (and video.mp4)."""
    from ..figures import draw_plan, error_figure
    from ..io import atomic_write, write_json, write_png

    out = Path(out_dir)
    paths = {}
    paths["metrics"] = write_json(out / "metrics.json", result.metrics)
    buf = io.StringIO()
    wr = csv.DictWriter(buf, fieldnames=TRAJECTORY_COLUMNS, lineterminator="\n")
    wr.writeheader()
    for r in result.trajectory:
        wr.writerow({k: ("" if r[k] is None else r[k]) for k in TRAJECTORY_COLUMNS})
    with atomic_write(out / "trajectory.csv", "w") as fh:
        fh.write(buf.getvalue())
    paths["trajectory"] = out / "trajectory.csv"
    paths["plan"] = result.plan.save(out / "plan.json")
    paths["labels"] = write_png(out / "labels.png", result.labels.astype(np.uint8))
    performed = np.array([[r["true_x"], r["true_y"]] for r in result.trajectory])
    paths["overlay"] = write_png(out / "overlay.png", draw_plan(result.plan, result.first_frame, performed))
    paths["error"] = error_figure(result, out / "error.png")
    if video:
        if result.frames is None:
            raise ValueError("video needs simulate(..., keep_frames=True)")
        from ..figures import write_video

        paths["video"] = write_video(result, out / "video.mp4")
    return paths
