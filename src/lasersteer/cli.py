"""Command-line interface: a thin layer over the Python API.

Exit status: 0 done; 2 a usage or input error (one line, ``lasersteer: error: ...``);
3 a procedure that stopped or ran out of time (one line, ``lasersteer: stopped: ...``,
after its outputs are written, so that they can be read); 1 a bug (one line; ``-v``
shows the traceback).
"""

from __future__ import annotations

import json
import logging
import shlex
import sys
from pathlib import Path
from typing import Optional

import typer

from ._version import __version__
from .errors import InputError, LaserSteerError, NotAvailableError, ProcedureIncomplete

log = logging.getLogger("lasersteer")

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Automatic laser steering for middle ear surgery (after So, Szewczyk & Tamadazte).")

#: The command line of this invocation, recorded in metrics.json.
_COMMAND: list[str] = []
#: The settings of this invocation (from --config, else the defaults).
_SETTINGS: list = []


def _settings():
    if not _SETTINGS:
        from .config import Settings

        _SETTINGS.append(Settings())
    return _SETTINGS[0]

PATTERN_NAMES = ("sinusoid", "raster", "contour")
ORDER_NAMES = ("auto", "exact", "brute", "heuristic", "ortools")


def _console(stderr: bool = False):
    from rich.console import Console

    # Piped output (CI logs, files) gets wide tables rather than 80-column truncation.
    stream = sys.stderr if stderr else sys.stdout
    return Console(file=stream, width=None if stream.isatty() else 200)


def _version_callback(value: bool) -> None:
    if value:
        print(f"lasersteer {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version_callback, is_eager=True,
                                 help="Print the version and exit."),
    verbose: int = typer.Option(0, "--verbose", "-v", count=True, help="More log output (-vv: debug)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Only errors."),
    config: Optional[Path] = typer.Option(None, "--config", help="A lasersteer.toml with detector, planner, control, "
                                          "gate and monitor settings ('lasersteer config --dump' shows every key)."),
) -> None:
    """Automatic laser steering for middle ear surgery (after So, Szewczyk & Tamadazte)."""
    from .config import load_settings

    level = logging.ERROR if quiet else (logging.WARNING, logging.INFO, logging.DEBUG)[min(verbose, 2)]
    _setup_logging(level)
    _SETTINGS[:] = [load_settings(config)]


def _setup_logging(level: int) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_LineFormatter())
    log.handlers[:] = [handler]
    log.setLevel(level)
    log.propagate = False


class _LineFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        return f"lasersteer: {record.levelname.lower()}: {record.getMessage()}"


def _parse_xy(text: str | None, what: str):
    if text is None:
        return None
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"{what} must be X,Y in pixels (e.g. 12.5,300), got {text!r}") from None
    if not (abs(x) < float("inf") and abs(y) < float("inf")):
        raise InputError(f"{what} must be finite pixel coordinates, got {text!r}")
    return x, y


def _choice(value: str, choices, option: str, what: str) -> str:
    if value not in choices:
        raise InputError(f"unknown {what} {value!r} ({option}); choose one of: {', '.join(choices)}")
    return value


@app.command()
def plan(
    image: Path = typer.Argument(..., help="Endoscope frame (PNG/JPEG, colour)."),
    out: Path = typer.Option(..., "--out", help="Where to write the plan JSON."),
    labels: Optional[Path] = typer.Option(None, "--labels", help="Label mask PNG (8/16-bit): non-zero = region. Default: detect the regions."),
    start: Optional[str] = typer.Option(None, "--start", help="Laser spot start X,Y in pixels. Default: detect the spot."),
    spot_diameter: Optional[float] = typer.Option(None, "--spot-diameter", help="Laser spot diameter d, pixels (default 5)."),
    mm_per_px: Optional[float] = typer.Option(None, "--mm-per-px", help="Scale on the tissue, mm per pixel (default 0.12)."),
    pattern: Optional[str] = typer.Option(None, "--pattern", help=f"Coverage pattern: {'|'.join(PATTERN_NAMES)} (default contour)."),
    order: Optional[str] = typer.Option(None, "--order", help=f"Region ordering: {'|'.join(ORDER_NAMES)} (default auto)."),
    margin: Optional[float] = typer.Option(None, "--margin", help="Clinical margin, px: how far the spot's rim may reach past a region's edge (default 0.25)."),
    overlay: Optional[Path] = typer.Option(None, "--overlay", help="Also write the plan drawn over the image (PNG)."),
    review: Optional[Path] = typer.Option(None, "--review", help="Also write the detector's review picture: every candidate, its score, kept or dropped and why (PNG)."),
    no_fire: Optional[Path] = typer.Option(None, "--no-fire", help="No-fire mask PNG (non-zero: never lase there, e.g. ossicles, facial nerve)."),
    small_regions: Optional[str] = typer.Option(None, "--small-regions", help="Regions smaller than the spot: error | skip | treat (default error)."),
    detector: Optional[Path] = typer.Option(None, "--detector", help="A detector model from 'lasersteer train-detector' (.npz) or benchmarks/train_cnn.py (.onnx) (default: the shipped one)."),
    method: Optional[str] = typer.Option(None, "--method", help="Residue detector: learned | cnn | classic (default learned: the per-pixel model, with the U-Net's veto)."),
    min_confidence: Optional[float] = typer.Option(None, "--min-confidence", help="Keep detected residues scoring at least this, 0-1."),
    dose_plan: Optional[bool] = typer.Option(None, "--dose-plan/--full-power", help="Plan the surgical laser's power along each scan for an even dose (default), or leave every scan at full power."),
    spot_profile: Optional[str] = typer.Option(None, "--spot-profile", help="The spot's profile the dose is planned for: top-hat | gaussian (default top-hat)."),
) -> None:
    """Plan the laser scan path of every region (paper §II-B, §II-C) and write it as JSON."""
    import dataclasses

    from .figures import draw_plan, review_picture
    from .io import OutputSet, read_image, read_labels
    from .pipeline import plan_with_detection
    from .planning.dose import SPOT_PROFILES
    from .vision.residues import METHODS

    st = _settings()
    pl = st.planner
    pattern = _choice(pattern or pl.pattern, PATTERN_NAMES, "--pattern", "pattern")
    order = _choice(order or pl.order, ORDER_NAMES, "--order", "ordering method")
    det_cfg = st.detector if method is None else dataclasses.replace(
        st.detector, method=_choice(method, METHODS, "--method", "detector method"))
    if min_confidence is not None and not 0.0 <= min_confidence <= 1.0:
        raise InputError(f"--min-confidence must be in [0, 1], got {min_confidence}")
    xy = _parse_xy(start, "--start")
    frame = read_image(image)
    mask = read_labels(labels) if labels is not None else None
    forbidden = read_labels(no_fire, "no-fire mask") if no_fire is not None else None
    result, detection = plan_with_detection(
        frame, labels=mask, start=xy, spot_diameter_px=pl.spot_diameter_px if spot_diameter is None else spot_diameter,
        mm_per_px=pl.mm_per_px if mm_per_px is None else mm_per_px, pattern=pattern, order=order,
        overlap=pl.overlap, edge_offset_px=pl.edge_offset_px if margin is None else margin, no_fire=forbidden,
        small_regions=small_regions or pl.small_regions, detector=detector, min_confidence=min_confidence,
        detector_config=det_cfg, dose_plan=pl.dose_plan if dose_plan is None else dose_plan,
        spot_profile=_choice(spot_profile or pl.spot_profile, SPOT_PROFILES, "--spot-profile", "spot profile"))
    with OutputSet() as files:
        files.text(out, result.to_json())
        if overlay is not None:
            files.png(overlay, draw_plan(result, frame))
        if review is not None:
            if detection is None:
                raise InputError("--review shows the detector's candidates; with --labels nothing was detected")
            files.png(review, review_picture(frame, detection, result))
    print(f"{len(result.regions)} regions, order {' '.join(map(str, result.order))}, "
          f"scan {result.scan_length_px:.0f} px, transit {result.transit_length_px:.0f} px -> {out}")


@app.command("train-detector")
def train_detector_cmd(
    images: Path = typer.Option(..., "--images", help="Folder of annotated frames (searched recursively)."),
    masks: Path = typer.Option(..., "--masks", help="Folder of label maps, same relative names as the frames."),
    out: Path = typer.Option(..., "--out", help="Where to write the model (.npz; .onnx for --architecture cnn)."),
    lesion_class: str = typer.Option("4", "--lesion-class", help="Label value(s) of tissue to treat, comma-separated."),
    tool_class: str = typer.Option("5,6", "--tool-class", help="Label value(s) of instruments and tubes (keep-out), comma-separated."),
    synthetic: int = typer.Option(200, "--synthetic", help="Domain-randomised synthetic views to add (0: none)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the synthetic views and the training."),
    architecture: str = typer.Option("mlp", "--architecture", help="mlp (the per-pixel model, .npz) | cnn (a U-Net for onnxruntime, .onnx)."),
    steps: int = typer.Option(3000, "--steps", help="cnn: training steps (about 0.4 s each on two cores)."),
) -> None:
    """Train a residue detector on a lab's own annotated frames (and synthetic views)."""
    from .vision.train import annotated_frames, train_detector

    architecture = _choice(architecture, ("mlp", "cnn"), "--architecture", "detector architecture")
    _require("sklearn", "train", "train-detector")
    if architecture == "cnn":
        if out.suffix.lower() != ".onnx":
            raise InputError(f"a cnn detector is an ONNX file: give --out a .onnx name, not {out.name}")
        if steps < 1:
            raise InputError(f"--steps must be at least 1, got {steps}")
        _require("torch", "train-cnn", "train-detector --architecture cnn")
        _require("onnx", "train-cnn", "train-detector --architecture cnn")

    def classes(text: str, opt: str) -> list[int]:
        try:
            vals = [int(v) for v in text.split(",") if v.strip()]
        except ValueError:
            raise InputError(f"{opt} must be label values separated by commas (e.g. 5,6), got {text!r}") from None
        if not vals:
            raise InputError(f"{opt} needs at least one label value")
        return vals

    if synthetic < 0:
        raise InputError(f"--synthetic must be 0 or more, got {synthetic}")
    from .io import check_writable

    check_writable(out.parent if str(out.parent) else Path("."))
    frames = list(annotated_frames(images, masks, classes(lesion_class, "--lesion-class"),
                                   classes(tool_class, "--tool-class")))
    if architecture == "cnn":
        from .vision.train_cnn import train_cnn_detector

        model = train_cnn_detector(frames, synthetic=synthetic, native=0, seed=seed, steps=steps)
        model.info.update({"name": out.stem, "command": " ".join(_COMMAND)})
        model.save(out)
        print(f"{len(frames)} annotated frames and {synthetic} synthetic views -> {out} "
              f"({model.info['parameters']} parameters, final loss {model.info['final_loss']:.3f})")
        return
    model = train_detector(frames, synthetic=synthetic, seed=seed)
    model.info.update({"name": out.stem, "command": " ".join(_COMMAND)})
    model.save(out)
    print(f"{len(frames)} annotated frames and {synthetic} synthetic views -> {out} "
          f"({model.info['samples']} pixels, validation accuracy {model.info['validation_score']:.3f})")


@app.command("config")
def config_cmd(
    dump: bool = typer.Option(False, "--dump", help="Print every setting's default (or the --config file's value), unit and reason."),
) -> None:
    """Show the configuration: 'lasersteer config --dump > lasersteer.toml' starts a file to edit."""
    from .config import dump_settings

    if not dump:
        raise InputError("nothing to do: use 'lasersteer config --dump'")
    print(dump_settings(_settings()))


@app.command("check-plan")
def check_plan_cmd(
    plan_file: Path = typer.Argument(..., help="A plan JSON file (lasersteer.plan/1)."),
    image: Optional[Path] = typer.Option(None, "--image", help="The frame it is for: its size and lit view are checked too."),
) -> None:
    """Check a saved plan: its format, its geometry, and the safety of what it asks the laser to do."""
    from .io import read_image
    from .pipeline import check_plan
    from .planning.plan import Plan

    p = Plan.load(plan_file)
    problems = check_plan(p, read_image(image) if image is not None else None)
    if problems:
        for line in problems:
            print(f"{plan_file}: {line}")
        raise InputError(f"{plan_file}: {len(problems)} problem(s), listed above; re-plan, or fix the file")
    print(f"{plan_file}: a valid lasersteer.plan/1 plan: {len(p.regions)} regions, {len(p.segments)} segments, "
          f"{p.image_size[0]}x{p.image_size[1]} px, spot {p.spot_diameter_px:g} px")


def _require(module: str, extra: str, what: str) -> None:
    import importlib.util

    if importlib.util.find_spec(module) is None:
        raise NotAvailableError(f"{what} needs the '{extra}' extra: pip install 'lasersteer[{extra}]'")


def _require_sim() -> None:
    """The simulated Panda and the figures need the sim extra."""
    _require("roboticstoolbox", "sim", "the simulator (the Panda's kinematics)")
    _require("matplotlib", "sim", "the simulator's figures")


def _run_with_progress(config, label: str, keep_frames: bool = False, record: str | None = None):
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from .sim.loop import simulate

    quiet = log.level >= logging.ERROR
    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>5.1f}%"),
                  TimeElapsedColumn(), console=_console(stderr=True), transient=True, disable=quiet) as bar:
        task = bar.add_task(label, total=1.0)
        result = simulate(config, progress=lambda f: bar.update(task, completed=f), keep_frames=keep_frames,
                          record=record)
        bar.update(task, completed=1.0)
    return result


#: The per-run columns of the terminal tables and bench.md: (header, metrics key).
RUN_COLUMNS = (("Number of regions", "regions_true"), ("Mean error (µm)", "mean_error_um"), ("STD (µm)", "std_error_um"),
               ("Cover (%)", "coverage_pct"), ("Cover of planned regions (%)", "coverage_planned_pct"),
               ("Error at waypoint (µm)", "desired_error_um"), ("Collateral (%)", "collateral_pct"),
               ("Time (s)", "procedure_time_s"), ("Paused (s)", "paused_time_s"),
               ("Identification (s)", "identification_time_s"), ("Fault events", "fault_events"),
               ("Off-residue surgical frames", "surgical_frames_off_region"),
               ("Outside allowed", "surgical_frames_outside_allowed"), ("Completed", "completed"))


def _cell(v) -> str:
    return "-" if v is None else (f"{v:.2f}" if isinstance(v, float) else str(v))


def _metrics_table(rows: list[dict], title: str):
    from rich.table import Table

    t = Table(title=title)
    t.add_column("Test", justify="right")
    for name, _ in RUN_COLUMNS:
        t.add_column(name, justify="right")
    for i, m in enumerate(rows, start=1):
        t.add_row(str(i), *[_cell(m.get(key)) for _, key in RUN_COLUMNS])
    return t


def _sim_config(seed, regions, controller, jacobian, regions_from, curvature: float = 0.0, faults=(),
                no_fire: bool = False):
    from .control.steering import CONTROLLERS
    from .sim.faults import default_fault
    from .sim.loop import SimConfig
    from .sim.plant import PlantConfig

    _choice(controller, CONTROLLERS, "--controller", "controller")
    _choice(jacobian, ("model", "estimated"), "--jacobian", "Jacobian")
    _choice(regions_from, ("detection", "truth"), "--regions-from", "region source")
    if not 1 <= regions <= 12:
        raise InputError(f"--regions must be between 1 and 12, got {regions}")
    if not 0.0 <= curvature <= 0.02:
        raise InputError(f"--surface-curvature must be in [0, 0.02] 1/mm (0: a plane), got {curvature}")
    st = _settings()
    import dataclasses

    control = dataclasses.replace(st.control, controller=controller)
    return SimConfig(seed=seed, n_regions=regions, controller=controller, jacobian=jacobian,
                     regions_from=regions_from, plant=PlantConfig(surface_curvature_per_mm=curvature),
                     faults=tuple(default_fault(f) for f in faults), no_fire=no_fire, control=control, gate=st.gate,
                     monitor=st.monitor, detector=st.detector, spot_diameter_px=st.planner.spot_diameter_px,
                     overlap=st.planner.overlap, edge_offset_px=st.planner.edge_offset_px)


def _finish_run(result, out: Path, video: bool, title: str) -> None:
    from .io import write_run

    from .config import settings_dict

    result.metrics["command"] = " ".join(_COMMAND) or None
    result.metrics["settings"] = settings_dict(_settings())
    paths = write_run(result, out, video=video)
    con = _console()
    con.print(_metrics_table([result.metrics], title))
    m = result.metrics
    for f in m["injected_faults"]:
        rec = "not recovered" if f["recovery_s"] is None else f"recovered {f['recovery_s']:.2f} s after it ended"
        con.print(f"  injected {f['kind']} at {f['start_s']:.2f} s: {rec}")
    if m["fault_events"]:
        kinds = sorted({f["kind"] for f in m["faults"]})
        con.print(f"  faults detected: {m['fault_events']} ({', '.join(kinds)})")
    con.print(f"  time: {m['procedure_time_s']:.1f} s after {m['identification_time_s']:.1f} s of identification "
              f"(paused {m['paused_time_s']:.1f} s, spot lost {m['lost_time_s']:.1f} s)")
    con.print(f"  surgical frames outside the allowed area: {m['surgical_frames_outside_allowed']}")
    for rid, why in (m.get("skipped_regions") or {}).items():
        con.print(f"  [yellow]region {rid} left untreated: {why}[/yellow]")
    for rid, why in (m.get("partly_treated_regions") or {}).items():
        con.print(f"  [yellow]region {rid} treated in part: {why}[/yellow]")
    con.print(f"  simulated {m['total_time_s']:.1f} s in {m['sim_wall_s']:.1f} s ({m['realtime_factor']:.0f}x real time)")
    for p in paths.values():
        con.print(f"  wrote {p}")
    if not m["completed"]:
        untreated = ", ".join(map(str, m["untreated_regions"])) or "none"
        raise ProcedureIncomplete(f"{m['stop_reason'] or 'not completed'}; untreated regions: {untreated} "
                                  f"(outputs written to {out})")


FAULT_HELP = ("dropped-frames | smoke | glare | spot-out-of-view | spot-gone | stall | wire-slip | latency-spike | "
              "tissue-shift | tracker-loss")


@app.command()
def simulate(
    out: Path = typer.Option(..., "--out", help="Output folder."),
    seed: int = typer.Option(0, "--seed", help="Scene and noise seed."),
    regions: int = typer.Option(4, "--regions", help="Number of residues in the scene."),
    controller: str = typer.Option("follow", "--controller", help="paper | follow."),
    jacobian: str = typer.Option("model", "--jacobian", help="model (calibrated) | estimated (model-free)."),
    regions_from: str = typer.Option("detection", "--regions-from",
                                     help="detection (real pipeline) | truth (ablation: perfect vision)."),
    curvature: float = typer.Option(0.0, "--surface-curvature",
                                    help="Tissue bowl curvature, 1/mm (0: a plane; 0.005 is gentle)."),
    video: bool = typer.Option(False, "--video", help="Also write video.mp4 of the run."),
    fault: list[str] = typer.Option([], "--fault", help=f"Inject a fault scenario (repeatable): {FAULT_HELP}."),
    no_fire: bool = typer.Option(False, "--no-fire", help="Add a no-fire zone (a band across one residue) to the scene."),
    record: bool = typer.Option(False, "--record", help="Also write run.mcap (frames, commands, laser, spot, path, events; opens in Foxglove)."),
    interlock: bool = typer.Option(False, "--interlock", help="Fit the simulated 1 kHz wire-tension interlock that cuts the surgical laser on a knock."),
    look: str = typer.Option("none", "--look", help="Another look for the run: the tissue recoloured and every frame "
                             "through another camera (train | held-out | bright | soft, each also -raw: "
                             "without JPEG); none: the renderer's own."),
    plan_start: str = typer.Option("image", "--plan-start", help="Where the plan starts: image (the spot found in the "
                                   "first frame) | drive (where the drive puts it, as --start tells plan; for a "
                                   "look whose aiming spot the first frame does not show)."),
    calibration_error: str = typer.Option("0,1", "--calibration-error", help="With --jacobian model: the calibration's "
                                          "error in the Jacobian the steering is given, DEGREES,SCALE (15,1: a hand-eye "
                                          "rotation of 15 degrees; 0,0.8: a scale a fifth short)."),
    refine_jacobian: Optional[bool] = typer.Option(None, "--refine-jacobian/--as-given", help="With --jacobian "
                                                   "model: learn the given Jacobian's calibration error online and "
                                                   "steer with it corrected (default), or use it as given "
                                                   "(control.refine_jacobian)."),
) -> None:
    """Simulate one closed-loop procedure and write metrics, trajectory, plan and figures (paper §III-IV)."""
    import dataclasses

    from .io import check_writable
    from .sim.randomize import LOOKS

    config = _sim_config(seed, regions, controller, jacobian, regions_from, curvature, fault, no_fire)
    if interlock:
        config = dataclasses.replace(config, interlock=True)
    if look != "none":
        config = dataclasses.replace(config, look=_choice(look, LOOKS, "--look", "look"))
    config = dataclasses.replace(config, plan_start=_choice(plan_start, ("image", "drive"), "--plan-start", "plan start"))
    try:
        deg, scale = (float(v) for v in calibration_error.split(","))
    except ValueError:
        raise InputError(f"--calibration-error must be DEGREES,SCALE (two numbers, e.g. 15,1), got "
                         f"{calibration_error!r}") from None
    config = dataclasses.replace(config, calibration_error=(deg, scale))
    if refine_jacobian is not None:
        config = dataclasses.replace(config, control=dataclasses.replace(config.control,
                                                                         refine_jacobian=refine_jacobian))
    check_writable(out)
    _require_sim()
    if video:
        _require("imageio_ffmpeg", "video", "--video")
    if record:
        _require("mcap_ros2", "record", "--record")
    result = _run_with_progress(config, f"{controller} / {jacobian}", keep_frames=video,
                                record=str(out / "run.mcap") if record else None)
    _finish_run(result, out, video, f"seed {seed}: {controller} controller, {jacobian} Jacobian")


BENCH_MODES = (("paper", "model"), ("follow", "model"), ("follow", "estimated"))

#: The averages table of ``bench``: (header, summary key); the terminal and bench.md print the same.
SUMMARY_COLUMNS = (("controller", "controller"), ("Jacobian", "jacobian"), ("mean error µm", "mean_error_um"),
                   ("STD µm", "std_error_um"), ("cover %", "coverage_pct"),
                   ("cover of planned regions %", "coverage_planned_pct"),
                   ("error at waypoint µm", "desired_error_um"), ("collateral %", "collateral_pct"),
                   ("time s", "procedure_time_s"), ("time / paper mode", "time_ratio"),
                   ("paused s", "paused_time_s"), ("identification s", "identification_time_s"),
                   ("fault events", "fault_events"), ("off-residue surgical frames", "surgical_frames_off_region"),
                   ("outside allowed", "surgical_frames_outside_allowed"), ("completed", "completed"),
                   ("sim speed x real time", "realtime_factor"))


@app.command()
def bench(
    trials: int = typer.Option(10, "--trials", help="Scenarios (3, 4, 5 regions in turn)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Also write bench.json and bench.md here."),
    seed: int = typer.Option(100, "--seed", help="Seed of the first scenario."),
    regions_from: str = typer.Option("detection", "--regions-from", help="detection | truth."),
) -> None:
    """The paper's Table 1 for each controller side by side, on the same scenarios."""
    from rich.progress import Progress
    from rich.table import Table

    from .sim.loop import simulate as run_sim

    if trials < 1:
        raise InputError(f"--trials must be at least 1, got {trials}")
    configs = [_sim_config(seed + i, 3 + i % 3, c, j, regions_from) for i in range(trials) for c, j in BENCH_MODES]
    if out is not None:
        from .io import check_writable

        check_writable(out)
    _require_sim()
    results: dict[tuple[str, str], list[dict]] = {m: [] for m in BENCH_MODES}
    with Progress(console=_console(stderr=True), transient=True, disable=log.level >= logging.ERROR) as bar:
        task = bar.add_task("scenarios", total=len(configs))
        for cfg in configs:
            results[(cfg.controller, cfg.jacobian)].append(run_sim(cfg).metrics)
            bar.advance(task)
    con = _console()
    summary = [summary_row(c, j, rows) for (c, j), rows in results.items()]
    paper_t = next((s["procedure_time_s"] for s in summary if s["controller"] == "paper"), None)
    for s in summary:
        s["time_ratio"] = s["procedure_time_s"] / paper_t if paper_t else None
    for (c, j), rows in results.items():
        con.print(_metrics_table(rows, f"Table 1, {c} controller, {j} Jacobian ({regions_from} regions)"))
    t = Table(title="Averages side by side (paper's Table 1: 85.78 µm, 25.46 µm, 98.12 %)")
    for header, _ in SUMMARY_COLUMNS:
        t.add_column(header, justify="right")
    for r in summary:
        t.add_row(*[_cell(r.get(key)) for _, key in SUMMARY_COLUMNS])
    con.print(t)
    if out is not None:
        from .io import OutputSet

        md = ["| " + " | ".join(h for h, _ in SUMMARY_COLUMNS) + " |", "|" + "---|" * len(SUMMARY_COLUMNS)]
        md += ["| " + " | ".join(_cell(r.get(k)) for _, k in SUMMARY_COLUMNS) + " |" for r in summary]
        with OutputSet() as files:
            files.json(out / "bench.json", {"trials": trials, "seed": seed, "regions_from": regions_from,
                                            "command": " ".join(_COMMAND) or None, "lasersteer_version": __version__,
                                            "runs": {f"{c}/{j}": rows for (c, j), rows in results.items()},
                                            "summary": summary})
            files.text(out / "bench.md", "\n".join(md))
        con.print(f"  wrote {out / 'bench.json'} and {out / 'bench.md'}")
    failed = [f"{m['controller']}/{m['jacobian']} seed {m['seed']}" for rows in results.values() for m in rows
              if not m["completed"]]
    if failed:
        raise ProcedureIncomplete(f"{len(failed)} of {len(configs)} runs did not complete: {', '.join(failed)}")


def summary_row(controller: str, jacobian: str, rows: list[dict]) -> dict:
    """Averages of a bench's runs for one controller and Jacobian (counts are sums)."""
    import numpy as np

    def mean(key):
        vals = [r[key] for r in rows if r.get(key) is not None]
        return float(np.mean(vals)) if vals else None

    out = {"controller": controller, "jacobian": jacobian}
    for key in ("mean_error_um", "std_error_um", "coverage_pct", "coverage_planned_pct", "collateral_pct",
                "procedure_time_s", "paused_time_s", "identification_time_s", "realtime_factor"):
        out[key] = mean(key)
    out["desired_error_um"] = mean("desired_error_um") if controller == "paper" else None
    for key in ("fault_events", "surgical_frames_off_region", "surgical_frames_outside_allowed"):
        out[key] = int(sum(r[key] for r in rows))
    out["completed"] = f"{sum(r['completed'] for r in rows)}/{len(rows)}"
    return out


@app.command()
def demo(
    out: Path = typer.Option(Path("out/demo"), "--out", help="Output folder."),
    seed: int = typer.Option(0, "--seed", help="Scene seed."),
    regions: int = typer.Option(4, "--regions", help="Number of residues in the built-in scene."),
    video: bool = typer.Option(False, "--video", help="Also write video.mp4."),
) -> None:
    """One simulated procedure on a built-in scene: detection, planning, visual servoing, metrics, figures."""
    from .io import check_writable

    config = _sim_config(seed, regions, "follow", "model", "detection")
    check_writable(out)
    _require_sim()
    if video:
        _require("imageio_ffmpeg", "video", "--video")
    result = _run_with_progress(config, "simulated procedure", keep_frames=video)
    print(f"plan: {len(result.plan.regions)} regions, order S = ({', '.join(map(str, result.plan.order))})")
    _finish_run(result, out, video, "demo: follow controller, model Jacobian, detected regions")


@app.command()
def replay(
    recording: Path = typer.Argument(..., help="A run.mcap written by 'simulate --record' or 'ros demo'."),
    out: Path = typer.Option(..., "--out", help="Output folder."),
    video: bool = typer.Option(False, "--video", help="Also write video.mp4 from the recorded frames."),
) -> None:
    """Re-score a recording and redraw its figures (metrics.json, overlay.png, error.png, dose.png)."""
    from .io import check_writable, write_run
    from .record import replay as replay_run

    _require("mcap_ros2", "record", "replay")
    _require("matplotlib", "sim", "the figures")
    result = replay_run(recording)  # reading is quick: a bad file is said before any folder is made
    check_writable(out)
    result.metrics["command"] = " ".join(_COMMAND) or None
    if result.first_frame is None:
        raise InputError(f"{recording} holds no camera frame to draw the figures on")
    paths = write_run(result, out, video=video)
    con = _console()
    con.print(_metrics_table([result.metrics], f"replay of {recording}"))
    for p in paths.values():
        con.print(f"  wrote {p}")


ros_app = typer.Typer(add_completion=False, no_args_is_help=True,
                      help="ROS 2 nodes (the ros extra): the steering node, the simulator node, both at once.")
app.add_typer(ros_app, name="ros")


def _ros_sim_config(seed: int, regions: int, drive: str, interlock: bool = False):
    import dataclasses

    from .sim.family import sample_drive

    cfg = _sim_config(seed, regions, "follow", "estimated", "detection")
    if drive == "panda":
        cfg = dataclasses.replace(cfg, arm_hold_gain=0.0)  # no joint states over the topics: no hold task
    elif drive.startswith("family:"):
        try:
            cfg = dataclasses.replace(cfg, drive=sample_drive(int(drive.split(":", 1)[1])))
        except ValueError:
            raise InputError(f"--drive must be 'panda' or 'family:SEED', got {drive!r}") from None
    else:
        raise InputError(f"--drive must be 'panda' or 'family:SEED', got {drive!r}")
    return dataclasses.replace(cfg, interlock=interlock)


@ros_app.command("steer")
def ros_steer(
    plan_file: Optional[Path] = typer.Option(None, "--plan", help="A plan JSON; default: detect and plan from the first frame."),
    params: Optional[Path] = typer.Option(None, "--params", help="Node parameters (YAML, TOML or JSON); ROS parameters (--ros-args) override them."),
    ros_args: list[str] = typer.Argument(None, help="--ros-args ... passed to rclpy (after --)."),
) -> None:
    """The steering node: frames in, actuator velocities and the laser out, every frame."""
    from .ros import require_ros

    require_ros()
    from .ros.steer_node import load_params, main as steer_main

    p = json.loads(params.read_text()) if params is not None and params.suffix == ".json" else load_params(params)
    if plan_file is not None:
        from .planning.plan import Plan

        Plan.load(plan_file)  # a bad plan is a one-line error now, not a node that stays safe forever
        p["plan"] = str(plan_file)
    steer_main(p, ["lasersteer", *(ros_args or [])])


@ros_app.command("sim")
def ros_sim(
    out: Path = typer.Option(..., "--out", help="Output folder (metrics.json, figures, run.mcap)."),
    seed: int = typer.Option(0, "--seed", help="Scene and noise seed."),
    regions: int = typer.Option(3, "--regions", help="Number of residues in the scene."),
    drive: str = typer.Option("panda", "--drive", help="panda | family:SEED (a drive of the plant family)."),
    time_scale: float = typer.Option(1.0, "--time-scale", help="Run this many times faster than real time."),
    free_running: bool = typer.Option(False, "--free-running", help="Do not wait for each frame's answer (as a real camera)."),
    no_record: bool = typer.Option(False, "--no-record", help="Do not write run.mcap."),
) -> None:
    """The simulator node: frames out at 25 Hz, velocities and the laser in; scores the procedure."""
    from .io import check_writable
    from .ros import require_ros

    require_ros()
    from .ros.sim_node import main as sim_main

    check_writable(out)
    cfg = _ros_sim_config(seed, regions, drive)
    rc = sim_main(cfg, out, 25.0, time_scale, not free_running, not no_record)
    if rc:
        m = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() else {}
        raise ProcedureIncomplete(f"{m.get('stop_reason') or 'not completed'} (outputs in {out})")


@ros_app.command("demo")
def ros_demo(
    out: Path = typer.Option(..., "--out", help="Output folder."),
    seed: int = typer.Option(0, "--seed", help="Scene seed."),
    regions: int = typer.Option(3, "--regions", help="Number of residues."),
    time_scale: float = typer.Option(8.0, "--time-scale", help="How much faster than real time the simulator runs."),
    free_running: bool = typer.Option(False, "--free-running", help="The simulator publishes at its rate whether or not a frame was answered, as a camera does (default: lockstep, which repeats 'simulate')."),
    recheck: float = typer.Option(0.0, "--recheck", help="The steering looks for residues again every this many seconds, in its worker thread (0: never)."),
) -> None:
    """The steering node and the simulator node as two processes: one procedure, metrics.json and run.mcap."""
    from .io import check_writable
    from .ros import require_ros

    require_ros()
    from .ros.demo import run_demo

    check_writable(out)
    m = run_demo(out, seed=seed, regions=regions, time_scale=time_scale, free_running=free_running,
                 recheck_every_s=recheck)
    _console().print(_metrics_table([m], f"ROS 2 demo, seed {seed} (two processes)"))
    print(f"  image to command: {m['image_to_command_ms_median']:.2f} ms median, "
          f"{m['image_to_command_ms_p99']:.2f} ms p99; wrote {out / 'metrics.json'} and {out / 'run.mcap'}")


def _usage_message(exc: BaseException) -> str | None:
    """The one-line message of a command-line usage error (typer's or click's), else None."""
    fmt = getattr(exc, "format_message", None)
    if callable(fmt) and hasattr(exc, "exit_code"):
        msg = " ".join(str(fmt()).split())
        ctx = getattr(exc, "ctx", None)
        cmd = getattr(ctx, "command_path", None) if ctx is not None else None
        return f"{msg} (see '{cmd or 'lasersteer'} --help')"
    return None


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``lasersteer`` command; returns the exit status."""
    args = sys.argv[1:] if argv is None else list(argv)
    _COMMAND[:] = ["lasersteer", *(shlex.quote(a) for a in args)]
    if not log.handlers:
        _setup_logging(logging.WARNING)
    try:
        rv = app(args=args, standalone_mode=False, prog_name="lasersteer")
    except ProcedureIncomplete as exc:
        print(f"lasersteer: stopped: {exc}", file=sys.stderr)
        return ProcedureIncomplete.exit_code
    except LaserSteerError as exc:
        print(f"lasersteer: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        where = f": {exc.filename}" if getattr(exc, "filename", None) else ""
        print(f"lasersteer: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("lasersteer: error: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the CLI's last line of defence
        if isinstance(exc, typer.Exit) or type(exc).__name__ == "Exit":
            return int(getattr(exc, "exit_code", 0) or 0)
        if type(exc).__name__ == "Abort":
            print("lasersteer: error: aborted", file=sys.stderr)
            return 2
        if type(exc).__name__ == "NoArgsIsHelpError":
            return 0  # bare ``lasersteer``: the help was printed, nothing went wrong
        msg = _usage_message(exc)
        if msg is not None:
            print(f"lasersteer: error: {msg}", file=sys.stderr)
            return 2
        if log.level <= logging.DEBUG:
            raise
        print(f"lasersteer: internal error: {type(exc).__name__}: {exc} (a bug; -vv shows the traceback)",
              file=sys.stderr)
        return 1
    return rv if isinstance(rv, int) else 0


def run() -> None:
    """Console-script wrapper: exit with :func:`main`'s status."""
    sys.exit(main())


if __name__ == "__main__":  # pragma: no cover
    run()
