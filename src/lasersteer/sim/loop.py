"""The closed loop: synthetic endoscope -> vision -> controller -> simulated robot, and its metrics.

Every frame is rendered by :mod:`lasersteer.sim.endoscope` and goes through the
real vision pipeline (the plan is made from the first frame by detection, the
spot is measured in every frame); the controller never reads the simulator's
ground truth. The truth is used only to score the run.

Each run is scored by :func:`lasersteer.metrics.score_run` (path error, cover of the
residue and of the planned regions, collateral, the safety counts, honest times); the
metrics also record the package version and the whole configuration.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from .._version import __version__
from ..errors import InputError, PlanningError
from ..control.gate import GateConfig
from ..control.monitor import MonitorConfig
from ..control.steering import ControlConfig, LaserSteering
from ..vision.detect import DetectorConfig
from ..metrics import DoseStats, score_run
from ..pipeline import plan_scan
from ..planning.plan import Plan
from .endoscope import make_scene
from .faults import FaultInjector
from .family import DriveConfig, make_drive
from .plant import PlantConfig

__all__ = ["SimConfig", "RunResult", "simulate", "config_dict", "sim_scene"]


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
    drive: a member of the plant family (:func:`lasersteer.sim.family.sample_drive`); None: the
        Panda + tool of ``plant``. ``plant`` always sets the camera (size, scale, frame rate).
    laser_power_w, spot_profile: the surgical laser, for the dose map ('top-hat': a multimode
        fibre's flat output, or 'gaussian'; the spot's diameter is ``spot_diameter_px``).
    dose_plan: plan the laser's power along each scan for an even dose of that spot profile
        (:mod:`lasersteer.planning.dose`); False: every scan at full power.
    gate, monitor, detector: the steering's laser gate, fault monitor and detector settings.
    interlock, interlock_latency_s: fit a wire-tension sensor (1 kHz) that sees a knock or a slip
        within this latency and trips the steering's hardware interlock (``step(interlock=True)``):
        the surgical laser is cut that long after the knock instead of a frame later.
    missed_periods: share of frame periods (at random, seeded) that the controller misses, as a
        free-running node on a loaded machine does: the drive holds the last velocity one period
        longer, and the next frame's stamp is two periods on.
    late_answers: share of frame periods (at random, seeded) whose answer reaches the drive after
        the period began, as a free-running node's on a loaded machine: the drive runs the command
        it held (the one before) over that period, the laser driver gets no new command in it
        (deadman as in a missed period), and the late command is the one held next. The loop tells
        the steering what ran (``LaserSteering.drive_ran``), as the ROS steering node does.
    aim_colour: the rendered aiming beam's colour, 'green' or 'red' (the steering is not told:
        its detector's ``spot_colour`` is 'auto' unless set).
    laser_timeout_s: the laser driver's deadman: a surgical command not renewed within this time
        of its own is cut (the aiming beam stays). In a missed period the surgical laser stays on
        for ``laser_timeout_s - dt`` (at most the period); ``inf``: a laser with no deadman.
    look: another look for the whole run (:func:`lasersteer.sim.randomize.random_look`, seeded by
        ``seed``): the mucosa and residues recoloured and every frame passed through a camera
        drawn from the named ranges of :data:`lasersteer.sim.randomize.LOOKS` ('train',
        'held-out', 'bright', 'soft', each also '-raw': without JPEG); None: the renderer's own
        colours and camera.
    calibration_error: a calibration's error in the model Jacobian the steering is given
        (``jacobian='model'``): (rotation in degrees, scale), so that the steering is given
        ``scale * R(rotation) @ J`` where the drive moves the spot by ``J`` (a hand-eye rotation,
        a wrong mm per px). (0, 1): exact.
    plan_start: where the plan starts: 'image' (the spot found in the first frame, as ``plan``
        finds it; a frame with no spot the search can tell is a ``PlanningError``) or 'drive'
        (where the drive puts the spot, as a user who passes ``--start`` tells it; the steering
        is told nothing more and finds the spot itself).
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
    drive: DriveConfig | None = None
    laser_power_w: float = 1.0
    spot_profile: str = "top-hat"
    dose_plan: bool = True
    gate: GateConfig = field(default_factory=GateConfig)
    monitor: MonitorConfig = field(default_factory=MonitorConfig)
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    interlock: bool = False
    interlock_latency_s: float = 0.003
    missed_periods: float = 0.0
    late_answers: float = 0.0
    laser_timeout_s: float = 0.05
    aim_colour: str = "green"
    look: str | None = None
    plan_start: str = "image"
    calibration_error: tuple[float, float] = (0.0, 1.0)

    def __post_init__(self):
        from .randomize import LOOKS

        deg, scale = (float(v) for v in self.calibration_error)
        if not (np.isfinite(deg) and np.isfinite(scale) and scale > 0):
            raise InputError(f"calibration_error must be (rotation in degrees, a positive scale), got "
                             f"{self.calibration_error}")

        if self.look is not None and self.look not in LOOKS:
            raise InputError(f"unknown look {self.look!r}; choose one of: {', '.join(LOOKS)}, or none")
        if self.plan_start not in ("image", "drive"):
            raise InputError(f"unknown plan_start {self.plan_start!r}; choose 'image' or 'drive'")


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
    dose: DoseStats | None = None
    no_fire: np.ndarray | None = None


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
             keep_frames: bool = False, record: str | None = None) -> RunResult:
    """Run one procedure; ``progress(fraction)`` is called as the path is done.

    ``record``: also write the run as an MCAP file there (:mod:`lasersteer.record`).
    """
    recorder = None
    if record is not None:
        from ..record import Recorder

        recorder = Recorder(record)
    try:
        result = _simulate(config, progress, keep_frames, recorder)
    except BaseException:
        if recorder is not None:
            recorder.abort()
        raise
    if recorder is not None:
        write_recording_tail(recorder, result)
        recorder.close()
    return result


def write_recording_tail(recorder, result: "RunResult") -> None:
    """What a recording needs besides its frames to be re-scored: the plan, the truth, the run."""
    recorder.text("plan", result.plan.to_json(), 0.0)
    recorder.labels(result.labels)
    recorder.path_msg(result.plan.path)
    cfg = result.config
    recorder.text("run", {"dt_s": cfg.plant.dt_s, "spot_diameter_px": cfg.spot_diameter_px,
                          "mm_per_px": cfg.plant.mm_per_px, "controller": cfg.controller, "jacobian": cfg.jacobian,
                          "seed": cfg.seed, "lasersteer_version": __version__, "metrics": result.metrics,
                          "laser_power_w": cfg.laser_power_w, "spot_profile": cfg.spot_profile}, 0.0)
    for e in result.metrics.get("events", []):
        recorder.text("events", e, float(e.get("t_s", 0.0)))


def sim_scene(config: SimConfig, drive):
    """The run's scene and its camera: (scene, camera), where ``camera(image, fov)`` is a rendered
    BGR frame (blood, smoke and glare in it) as the run's camera delivers it: through
    ``config.look``'s camera, or as it is without a look (None stays None: a dropped frame)."""
    pc = config.plant
    linear = config.drive is not None and config.drive.kind == "linear"
    scene = make_scene(config.seed, n_regions=config.n_regions, size_wh=pc.size_wh,
                       radius_px=config.region_radius_px, spot_diameter_px=config.spot_diameter_px,
                       noise_sigma=config.drive.noise_sigma if linear else pc.noise_sigma,
                       keep_clear_xy=drive.spot_px(), keep_clear_px=40.0, aim_colour=config.aim_colour)
    if config.look is None:
        return scene, lambda image, fov: image
    from .randomize import LOOKS, random_look

    scene, look = random_look(scene, np.random.default_rng(config.seed + 611953), LOOKS[config.look])
    noise_rng = np.random.default_rng(config.seed + 86028121)  # the camera's own: the loop's draws stay as they were
    return scene, lambda image, fov: None if image is None else look.apply(image, noise_rng, fov)


def _simulate(config: SimConfig, progress, keep_frames: bool, recorder) -> RunResult:
    wall0 = time.perf_counter()
    pc = config.plant
    drive = make_drive(config.drive, pc, pc.size_wh, arm_weight=config.arm_weight,
                       arm_hold_gain=config.arm_hold_gain)
    linear = config.drive is not None and config.drive.kind == "linear"
    scene, camera = sim_scene(config, drive)
    rng = np.random.default_rng(config.seed + 7919)
    truth = scene.labels
    dt = pc.dt_s
    history = [drive.spot_px().copy()]
    offsets = [np.zeros(2)]
    first = scene.render(history[-1], laser="aim", rng=rng)
    first = replace(first, image=camera(first.image, first.fov))
    pattern = config.pattern or ("sinusoid" if config.controller == "paper" else "contour")
    no_fire = _no_fire_mask(truth, np.random.default_rng(config.seed + 31)) if config.no_fire else None
    start = tuple(float(c) for c in history[-1]) if config.plan_start == "drive" else None
    try:
        plan = plan_scan(first.image, labels=truth if config.regions_from == "truth" else None, start=start,
                         spot_diameter_px=config.spot_diameter_px, mm_per_px=pc.mm_per_px, pattern=pattern,
                         overlap=config.overlap, edge_offset_px=config.edge_offset_px, no_fire=no_fire,
                         small_regions="treat", detector_config=config.detector, spot_profile=config.spot_profile,
                         dose_plan=config.dose_plan)  # slivers a no-fire zone cuts off too
    except PlanningError as e:
        if start is None and str(e).startswith("no laser spot found"):
            raise PlanningError("no laser spot found in the run's first frame (a beam too faint for this look's "
                                "camera?); start the plan where the drive puts the spot, plan_start='drive' "
                                "(--plan-start drive): the steering then finds the spot by its motion") from e
        raise
    control = config.control
    jac = None
    if config.jacobian == "model":
        # A calibrated platform knows its model, its camera's latency and its drive's lag, and
        # its wires' play and friction. Without the model the controller is told nothing: the
        # start-up identification measures the Jacobian, the loop's delay and the play itself.
        jac = drive.model_jacobian
        deg, scale = (float(v) for v in config.calibration_error)
        if (deg, scale) != (0.0, 1.0):
            th = np.radians(deg)
            off = scale * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
            jac = lambda f=drive.model_jacobian: off @ np.asarray(f(), float)  # noqa: E731
        lag = config.drive.lag_s if linear else 0.0
        control = replace(control, latency_frames=drive.latency_frames, lag_s=lag)
        if config.compensate and control.backlash is None:
            backlash, stiction = drive.calibration()
            control = replace(control, backlash=backlash, stiction=stiction)
    steer = LaserSteering(plan, dt=dt, n_actuators=drive.n_actuators, jacobian=jac, controller=config.controller,
                          weights=drive.weights, config=control, gate=config.gate, monitor=config.monitor,
                          detector=config.detector, tracking=config.tracking, max_rate=drive.max_rate)
    inject = FaultInjector(config.faults, drive, np.random.default_rng(config.seed + 104729))
    rows: list[dict] = []
    frames = [] if keep_frames else None
    laser = "aim"
    n_max = int(config.max_time_s / dt)
    t_id_end: float | None = None if config.jacobian == "estimated" else 0.0
    miss_rng = np.random.default_rng(config.seed + 15485863)
    late_rng = np.random.default_rng(config.seed + 32452843)
    last_velocity = np.zeros(drive.n_actuators)
    for k in range(n_max):
        t_f = None if t_id_end is None else k * dt - t_id_end
        inject.plant_events(t_f, steer)
        if config.missed_periods > 0 and rows and miss_rng.uniform() < config.missed_periods:
            # The controller misses this period: no frame is answered, the drive goes on as last
            # commanded, the laser driver's deadman cuts a surgical laser that is not renewed, and
            # the period is scored like any other.
            offsets.append(inject.tissue_offset(t_f))
            true = drive.spot_px().copy()
            history.append(true)
            on_s = min(dt, max(0.0, config.laser_timeout_s - dt)) if laser == "surgical" else 0.0
            missed_laser = "surgical" if on_s >= dt else ("aim" if laser != "off" else "off")
            rows.append({**rows[-1], "t_s": k * dt, "frame": k, "true_x": float(true[0]), "true_y": float(true[1]),
                         "tissue_dx": float(offsets[-1][0]), "tissue_dy": float(offsets[-1][1]),
                         "laser": missed_laser, "laser_on_s": on_s, "knocked": inject.knocked(t_f),
                         "missed": True, "laser_power": rows[-1].get("laser_power", 0.0) if on_s > 0 else 0.0})
            laser = missed_laser
            drive.apply(last_velocity, dt)
            continue
        offsets.append(inject.tissue_offset(t_f))
        true = drive.spot_px().copy()
        history.append(true)
        lag_frames = drive.latency_frames + inject.extra_latency(t_f)
        i = max(0, len(history) - 1 - lag_frames)
        shown_laser = laser if laser != "off" else "aim"
        frame = scene.render(history[i], laser="off" if inject.bleeding(t_f) else shown_laser, offset_px=offsets[i],
                             rng=rng)
        image = camera(inject.camera(frame, t_f, scene, history[i], shown_laser), frame.fov)
        jolt = config.interlock and inject.knocked(t_f)  # the wire-tension sensor sees it within ms
        was_surgical = laser == "surgical"
        cmd = steer.step(image, secondary=drive.secondary(), stamp_s=(i - 1) * dt, interlock=jolt,
                         received_s=k * dt)
        if cmd.phase != "identify" and t_id_end is None:
            t_id_end = k * dt
        applied, applied_laser, on_s = np.asarray(cmd.velocity, float), cmd.laser, None
        late = config.late_answers > 0 and k > 0 and late_rng.uniform() < config.late_answers and not cmd.done
        if late:
            # The answer missed its period: the drive ran what it held, the laser what it had (to
            # its deadman); the steering is told, as the ROS node tells it.
            steer.drive_ran(last_velocity)
            applied = last_velocity
            on_s = min(dt, max(0.0, config.laser_timeout_s - dt)) if laser == "surgical" else 0.0
            applied_laser = "surgical" if on_s >= dt else ("aim" if laser != "off" else "off")
        rows.append({
            "t_s": k * dt, "frame": k, "phase": cmd.phase, "region": cmd.region,
            "desired_x": None if cmd.desired_px is None else cmd.desired_px[0],
            "desired_y": None if cmd.desired_px is None else cmd.desired_px[1],
            "measured_x": None if cmd.measured_px is None else cmd.measured_px[0],
            "measured_y": None if cmd.measured_px is None else cmd.measured_px[1],
            "true_x": float(true[0]), "true_y": float(true[1]), "laser": applied_laser,
            "tissue_dx": float(offsets[-1][0]), "tissue_dy": float(offsets[-1][1]),
            "injected": ";".join(f.kind for f in inject.active(t_f)), "detected": ";".join(cmd.faults),
            # The laser on during this frame: the decision's whole period, or, when the interlock cut a
            # surgical laser the knock caught on, only the sensor's latency.
            "laser_on_s": (on_s if late else config.interlock_latency_s if jolt and was_surgical else
                           (dt if cmd.laser == "surgical" else 0.0)),
            "knocked": inject.knocked(t_f), "missed": False,
            "laser_power": (rows[-1].get("laser_power", 0.0) if on_s else 0.0) if late else cmd.laser_power,
        })
        if frames is not None:
            frames.append(frame.image if image is None else image)
        if recorder is not None:
            if image is not None:
                recorder.frame(image, (i - 1) * dt)
            recorder.command(cmd.velocity, cmd.laser, k * dt, cmd.laser_power)
            recorder.row(rows[-1])
        laser = applied_laser
        last_velocity = np.asarray(cmd.velocity, float)
        drive.apply(applied, dt)
        if progress is not None and k % 25 == 0:
            progress(steer.progress)
        if cmd.done:
            break
    end = drive.spot_px()
    rows.append({**rows[-1], "t_s": len(rows) * dt, "frame": len(rows), "true_x": float(end[0]),
                 "true_y": float(end[1]), "laser": "off", "laser_power": 0.0,
                 "phase": "done" if not steer.stop_reason else "stopped"})
    wall = time.perf_counter() - wall0
    report = steer.report()
    if not steer.done:
        report = {**report, "stop_reason": f"time limit of {config.max_time_s:.0f} s reached"}
    keep = None
    if no_fire is not None:
        from ..planning.zones import keep_out_mask

        keep = keep_out_mask(no_fire, config.spot_diameter_px)
    metrics = {"lasersteer_version": __version__, "seed": config.seed, "controller": config.controller,
               "jacobian": config.jacobian, "regions_from": config.regions_from,
               "drive": "panda" if not linear else config.drive.describe()}
    plan = steer.plan_followed  # the opening transit may start where the identification left the spot
    scored, dose = score_run(plan, rows, truth, spot_diameter_px=config.spot_diameter_px, mm_per_px=pc.mm_per_px,
                             dt_s=dt, keep_out=keep, controller=config.controller, report=report,
                             injected=config.faults, power_w=config.laser_power_w, profile=config.spot_profile)
    metrics.update(scored)
    metrics.update({k: report.get(k) for k in ("identified_backlash", "identified_stiction", "identified_delay_frames",
                                                "identified_lag_s",
                                                "identification_rejected_pulses", "irregular_periods", "late_answers",
                                                "faint_spots_rejected", "untold_late_answer_seen", "gate_refusals",
                                                "skipped_regions", "partly_treated_regions")})
    metrics.update({"sim_wall_s": wall, "realtime_factor": metrics["total_time_s"] / max(wall, 1e-9),
                    "config": config_dict(config), "command": None})
    if recorder is not None:
        recorder.row(rows[-1])
    return RunResult(config, plan, rows, metrics, truth, first.image, frames, dose, no_fire)


def config_dict(config: "SimConfig") -> dict:
    """The run's whole configuration as plain JSON data (dataclasses as dicts, tuples as lists)."""
    def plain(v):
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (tuple, list)):
            return [plain(x) for x in v]
        if isinstance(v, np.ndarray):
            return v.tolist()
        if isinstance(v, (np.floating, np.integer)):
            return v.item()
        return v

    return plain(config)
