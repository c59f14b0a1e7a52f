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
* collateral: healthy pixels so swept, as a share of residue area;
* surgical frames off-residue: frames where the surgical laser fired with the true
  spot centre on a healthy pixel (the safety invariant wants 0);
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
from .endoscope import make_scene
from .plant import Plant, PlantConfig

__all__ = ["SimConfig", "RunResult", "simulate", "write_run", "TRAJECTORY_COLUMNS"]

TRAJECTORY_COLUMNS = ("t_s", "frame", "phase", "region", "desired_x", "desired_y", "measured_x", "measured_y",
                      "true_x", "true_y", "laser")


@dataclass(frozen=True)
class SimConfig:
    """One simulated procedure.

    pattern None: the paper's sinusoid for controller 'paper', 'contour' otherwise.
    jacobian: 'model' (from the robot and camera model) or 'estimated' (identified, then Broyden).
    regions_from: 'detection' (the real pipeline, the default) or 'truth', an ablation
        that plans on the scene's true labels to separate control errors from vision errors.
    overlap: share of d by which neighbouring passes overlap in the plan (room for tracking error).
    edge_offset_px: the outer pass runs this much closer than d/2 to the outline, to absorb
        tracking error (coverage up, collateral up; see benchmarks/RESULTS.md).
    compensate: give the follower the wires' calibrated backlash
        and friction (the paper's law never uses them).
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
    edge_offset_px: float = 0.2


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
    first = scene.render(history[-1], laser="aim", rng=rng)
    pattern = config.pattern or ("sinusoid" if config.controller == "paper" else "contour")
    plan = plan_scan(first.image, labels=truth if config.regions_from == "truth" else None,
                     spot_diameter_px=config.spot_diameter_px, mm_per_px=pc.mm_per_px, pattern=pattern,
                     overlap=config.overlap, edge_offset_px=config.edge_offset_px)
    q_rest = plant.q[:7].copy()
    jac = (lambda: plant.image_jacobian(np.concatenate([plant.q[:7], plant.motor]))) \
        if config.jacobian == "model" else None
    # The camera's latency is a known property of the set-up, like its frame rate.
    control = replace(config.control, latency_frames=pc.latency_frames)
    if config.compensate and control.backlash is None:
        # A calibrated platform knows its wires' play and friction too.
        control = replace(control, backlash=(0.0,) * 7 + (pc.backlash_rad,) * 2,
                          stiction=(0.0,) * 7 + (pc.stiction_rad_s,) * 2)
    steer = LaserSteering(plan, dt=dt, n_actuators=9, jacobian=jac, controller=config.controller,
                          weights=np.r_[np.full(7, config.arm_weight), 1.0, 1.0], config=control)
    rows: list[dict] = []
    frames = [] if keep_frames else None
    laser = "aim"
    n_max = int(config.max_time_s / dt)
    id_frames = 0
    for k in range(n_max):
        true = plant.spot_px().copy()
        history.append(true)
        shown = history[max(0, len(history) - 1 - pc.latency_frames)]
        frame = scene.render(shown, laser=laser if laser != "off" else "aim", rng=rng)
        secondary = np.zeros(9)
        secondary[:7] = -config.arm_hold_gain * (plant.q[:7] - q_rest)
        cmd = steer.step(frame.image, secondary=secondary)
        if cmd.phase == "identify":
            id_frames += 1
        rows.append({
            "t_s": k * dt, "frame": k, "phase": cmd.phase, "region": cmd.region,
            "desired_x": None if cmd.desired_px is None else cmd.desired_px[0],
            "desired_y": None if cmd.desired_px is None else cmd.desired_px[1],
            "measured_x": None if cmd.measured_px is None else cmd.measured_px[0],
            "measured_y": None if cmd.measured_px is None else cmd.measured_px[1],
            "true_x": float(true[0]), "true_y": float(true[1]), "laser": cmd.laser,
        })
        if frames is not None:
            frames.append(frame.image)
        laser = cmd.laser
        plant.apply(cmd.velocity, dt)
        if progress is not None and k % 25 == 0:
            progress(steer._sigma / max(steer.path.length, 1e-9) if steer.controller == "follow"
                     else steer._wp / max(len(steer._waypoints) - 1, 1))
        if cmd.done:
            break
    end = plant.spot_px()
    rows.append({**rows[-1], "t_s": len(rows) * dt, "frame": len(rows), "true_x": float(end[0]),
                 "true_y": float(end[1]), "laser": "off", "phase": "done"})
    wall = time.perf_counter() - wall0
    metrics = _metrics(config, plan, rows, truth, id_frames, wall, steer.done)
    return RunResult(config, plan, rows, metrics, truth, first.image, frames)


def steering_rows(rows: list[dict]) -> list[dict]:
    """The frames in which the spot was being steered along the plan (not identification, not done)."""
    return [r for r in rows if r["phase"] in ("transit", "scan", "lost")]


def _metrics(config: SimConfig, plan: Plan, rows, truth, id_frames: int, wall_s: float, completed: bool) -> dict:
    pc = config.plant
    dt = pc.dt_s
    steer_rows = steering_rows(rows)
    err_px = distance_to_path(plan.path, [[r["true_x"], r["true_y"]] for r in steer_rows])
    um = pc.mm_per_px * 1000.0
    burned = _burned(rows)
    swept = swept_mask(truth.shape, burned, config.spot_diameter_px / 2)
    region = truth > 0
    n_region = max(int(region.sum()), 1)
    h, w = truth.shape
    off = 0
    for r in rows:
        if r["laser"] == "surgical":
            x, y = int(round(r["true_x"])), int(round(r["true_y"]))
            if not (0 <= x < w and 0 <= y < h) or truth[y, x] == 0:
                off += 1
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
        "surgical_frames": sum(r["laser"] == "surgical" for r in rows),
        "surgical_frames_off_region": off,
        "path_length_px": polyline_length(path),
        "planned_length_px": plan.scan_length_px + plan.transit_length_px,
        "procedure_time_s": procedure_s,
        "identification_time_s": id_frames * dt,
        "frames": len(rows) - 1,
        "completed": bool(completed),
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
