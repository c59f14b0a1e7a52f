"""Command-line interface: a thin layer over the Python API.

Every deliberate error prints one line, ``lasersteer: error: ...``, and exits 2.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from .errors import LaserSteerError, InputError
from .planning.ordering import ORDER_METHODS
from .planning.patterns import PATTERNS
from .sim.faults import FAULT_KINDS

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Automatic laser steering for middle ear surgery (after So, Szewczyk & Tamadazte).")
# Piped output (CI logs, files) gets wide tables rather than 80-column truncation.
console = Console(width=None if sys.stdout.isatty() else 200)


def _parse_xy(text: str | None, what: str):
    if text is None:
        return None
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"{what} must be X,Y in pixels (e.g. 12.5,300), got {text!r}") from None
    return x, y


@app.command()
def plan(
    image: Path = typer.Argument(..., help="Endoscope frame (PNG/JPEG, colour)."),
    labels: Optional[Path] = typer.Option(None, "--labels", help="Label mask PNG (8/16-bit): non-zero = region. Default: detect the regions."),
    start: Optional[str] = typer.Option(None, "--start", help="Laser spot start X,Y in pixels. Default: detect the spot."),
    spot_diameter: float = typer.Option(5.0, "--spot-diameter", help="Laser spot diameter d, pixels."),
    mm_per_px: float = typer.Option(0.12, "--mm-per-px", help="Scale on the tissue, mm per pixel."),
    pattern: str = typer.Option("contour", "--pattern", help=f"Coverage pattern: {'|'.join(PATTERNS)}."),
    order: str = typer.Option("auto", "--order", help=f"Region ordering: {'|'.join(ORDER_METHODS)}."),
    out: Path = typer.Option(..., "--out", help="Where to write the plan JSON."),
    overlay: Optional[Path] = typer.Option(None, "--overlay", help="Also write the plan drawn over the image (PNG)."),
    no_fire: Optional[Path] = typer.Option(None, "--no-fire", help="No-fire mask PNG (non-zero: never lase there, e.g. ossicles, facial nerve)."),
    small_regions: str = typer.Option("error", "--small-regions", help="Regions smaller than the spot: error | skip | treat."),
) -> None:
    """Plan the laser scan path of every region (paper §II-B, §II-C) and write it as JSON."""
    from .figures import draw_plan
    from .io import read_image, read_labels, write_png
    from .planning.plan import plan_scan

    frame = read_image(image)
    mask = read_labels(labels) if labels is not None else None
    forbidden = read_labels(no_fire) if no_fire is not None else None
    result = plan_scan(frame, labels=mask, start=_parse_xy(start, "--start"), spot_diameter_px=spot_diameter,
                       mm_per_px=mm_per_px, pattern=pattern, order=order, no_fire=forbidden,
                       small_regions=small_regions)
    result.save(out)
    if overlay is not None:
        write_png(overlay, draw_plan(result, frame))
    console.print(f"{len(result.regions)} regions, order {' '.join(map(str, result.order))}, "
                  f"scan {result.scan_length_px:.0f} px, transit {result.transit_length_px:.0f} px -> {out}")


def _run_with_progress(config, label: str, keep_frames: bool = False):
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from .sim.loop import simulate

    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>5.1f}%"),
                  TimeElapsedColumn(), console=console, transient=False) as bar:
        task = bar.add_task(label, total=1.0)
        result = simulate(config, progress=lambda f: bar.update(task, completed=f), keep_frames=keep_frames)
        bar.update(task, completed=1.0)
    return result


def _metrics_table(rows: list[dict], title: str) -> Table:
    t = Table(title=title)
    cols = [("Test", None), ("Number of regions", "regions_true"), ("Mean error (µm)", "mean_error_um"),
            ("STD (µm)", "std_error_um"), ("Cover (%)", "coverage_pct"),
            ("Cover of planned regions (%)", "coverage_planned_pct"),
            ("Error at waypoint (µm)", "desired_error_um"), ("Collateral (%)", "collateral_pct"),
            ("Time (s)", "procedure_time_s"), ("Off-residue surgical frames", "surgical_frames_off_region"),
            ("Outside allowed (d/2)", "surgical_frames_outside_allowed"),
            ("Completed", "completed")]
    for name, _ in cols:
        t.add_column(name, justify="right")
    for i, m in enumerate(rows, start=1):
        cells = []
        for name, key in cols:
            if key is None:
                cells.append(str(i))
                continue
            v = m.get(key)
            cells.append("-" if v is None else (f"{v:.2f}" if isinstance(v, float) else str(v)))
        t.add_row(*cells)
    return t


def _sim_config(seed, regions, controller, jacobian, regions_from, curvature: float = 0.0, faults=(),
                no_fire: bool = False):
    from .control.servo import CONTROLLERS
    from .sim.loop import SimConfig

    if controller not in CONTROLLERS:
        raise InputError(f"unknown controller {controller!r}; choose one of: {', '.join(CONTROLLERS)}")
    if jacobian not in ("model", "estimated"):
        raise InputError(f"--jacobian must be 'model' or 'estimated', got {jacobian!r}")
    if regions_from not in ("detection", "truth"):
        raise InputError(f"--regions-from must be 'detection' or 'truth', got {regions_from!r}")
    if not 1 <= regions <= 12:
        raise InputError(f"--regions must be between 1 and 12, got {regions}")
    if not 0.0 <= curvature <= 0.02:
        raise InputError(f"--surface-curvature must be in [0, 0.02] 1/mm (0: a plane), got {curvature}")
    from .sim.plant import PlantConfig

    from .sim.faults import default_fault

    return SimConfig(seed=seed, n_regions=regions, controller=controller, jacobian=jacobian,
                     regions_from=regions_from, plant=PlantConfig(surface_curvature_per_mm=curvature),
                     faults=tuple(default_fault(f) for f in faults), no_fire=no_fire)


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
    fault: list[str] = typer.Option([], "--fault", help=f"Inject a fault scenario (repeatable): {' | '.join(FAULT_KINDS)}."),
    no_fire: bool = typer.Option(False, "--no-fire", help="Add a no-fire zone (a band across one residue) to the scene."),
) -> None:
    """Simulate one closed-loop procedure and write metrics, trajectory, plan and figures (paper §III-IV)."""
    from .sim.loop import write_run

    config = _sim_config(seed, regions, controller, jacobian, regions_from, curvature, fault, no_fire)
    result = _run_with_progress(config, f"{controller} / {jacobian}", keep_frames=video)
    paths = write_run(result, out, video=video)
    console.print(_metrics_table([result.metrics], f"seed {seed}: {controller} controller, {jacobian} Jacobian"))
    m = result.metrics
    for f in m["faults"]:
        rec = "not recovered" if f["recovery_s"] is None else f"recovered {f['recovery_s']:.2f} s after it ended"
        console.print(f"  fault {f['kind']} at {f['start_s']:.2f} s: {rec}")
    if m["stop_reason"]:
        console.print(f"  stopped: {m['stop_reason']}; untreated regions: {m['untreated_regions']}")
    console.print(f"  surgical frames outside the allowed area: {m['surgical_frames_outside_allowed']}")
    for p in paths.values():
        console.print(f"  wrote {p}")


BENCH_MODES = (("paper", "model"), ("follow", "model"), ("follow", "estimated"))


@app.command()
def bench(
    trials: int = typer.Option(10, "--trials", help="Scenarios (3, 4, 5 regions in turn)."),
    out: Optional[Path] = typer.Option(None, "--out", help="Also write bench.json and bench.md here."),
    seed: int = typer.Option(100, "--seed", help="Seed of the first scenario."),
    regions_from: str = typer.Option("detection", "--regions-from", help="detection | truth."),
) -> None:
    """The paper's Table 1 for each controller side by side, on the same scenarios."""
    from .sim.loop import simulate as run_sim

    if trials < 1:
        raise InputError(f"--trials must be at least 1, got {trials}")
    configs = [_sim_config(seed + i, 3 + i % 3, c, j, regions_from) for i in range(trials) for c, j in BENCH_MODES]
    from rich.progress import Progress

    results: dict[tuple[str, str], list[dict]] = {m: [] for m in BENCH_MODES}
    with Progress(console=console) as bar:
        task = bar.add_task("scenarios", total=len(configs))
        for cfg in configs:
            results[(cfg.controller, cfg.jacobian)].append(run_sim(cfg).metrics)
            bar.advance(task)
    summary = []
    for (c, j), rows in results.items():
        console.print(_metrics_table(rows, f"Table 1, {c} controller, {j} Jacobian ({regions_from} regions)"))
        summary.append(_summary_row(c, j, rows))
    t = Table(title="Averages side by side (paper's Table 1: 85.78 µm, 25.46 µm, 98.12 %)")
    for col in ("controller", "Jacobian", "mean error µm", "STD µm", "cover %", "error at waypoint µm",
                "collateral %", "time s", "off-residue surgical frames", "outside allowed (d/2)", "completed",
                "sim speed x real time"):
        t.add_column(col, justify="right")
    for r in summary:
        t.add_row(*[f"{v:.2f}" if isinstance(v, float) else str(v) for v in r.values()])
    console.print(t)
    if out is not None:
        from .io import atomic_write, write_json

        write_json(out / "bench.json", {"trials": trials, "seed": seed, "regions_from": regions_from,
                                        "runs": {f"{c}/{j}": rows for (c, j), rows in results.items()},
                                        "summary": summary})
        with atomic_write(out / "bench.md", "w") as fh:
            keys = list(summary[0])
            fh.write("| " + " | ".join(keys) + " |\n|" + "---|" * len(keys) + "\n")
            for r in summary:
                fh.write("| " + " | ".join(f"{v:.2f}" if isinstance(v, float) else str(v) for v in r.values()) + " |\n")
        console.print(f"  wrote {out / 'bench.json'} and {out / 'bench.md'}")


def _summary_row(controller: str, jacobian: str, rows: list[dict]) -> dict:
    def mean(key):
        vals = [r[key] for r in rows if r.get(key) is not None]
        return float(np.mean(vals)) if vals else None

    return {"controller": controller, "jacobian": jacobian, "mean_error_um": mean("mean_error_um"),
            "std_error_um": mean("std_error_um"), "coverage_pct": mean("coverage_pct"),
            "coverage_planned_pct": mean("coverage_planned_pct"),
            "desired_error_um": mean("desired_error_um") if controller == "paper" else "-",
            "collateral_pct": mean("collateral_pct"), "procedure_time_s": mean("procedure_time_s"),
            "surgical_frames_off_region": int(sum(r["surgical_frames_off_region"] for r in rows)),
            "surgical_frames_outside_allowed": int(sum(r["surgical_frames_outside_allowed"] for r in rows)),
            "completed": f"{sum(r['completed'] for r in rows)}/{len(rows)}",
            "realtime_factor": mean("realtime_factor")}


@app.command()
def demo(
    out: Path = typer.Option(Path("out/demo"), "--out", help="Output folder."),
    seed: int = typer.Option(0, "--seed", help="Scene seed."),
    regions: int = typer.Option(4, "--regions", help="Number of residues in the built-in scene."),
    video: bool = typer.Option(False, "--video", help="Also write video.mp4."),
) -> None:
    """One simulated procedure on a built-in scene: detection, planning, visual servoing, metrics, figures."""
    from .sim.loop import write_run

    config = _sim_config(seed, regions, "follow", "model", "detection")
    result = _run_with_progress(config, "simulated procedure", keep_frames=video)
    paths = write_run(result, out, video=video)
    console.print(_metrics_table([result.metrics], "demo: follow controller, model Jacobian, detected regions"))
    console.print(f"plan: {len(result.plan.regions)} regions, order S = ({', '.join(map(str, result.plan.order))}); "
                  f"simulated {result.metrics['frames'] * result.config.plant.dt_s:.1f} s in "
                  f"{result.metrics['sim_wall_s']:.1f} s ({result.metrics['realtime_factor']:.0f}x real time)")
    for p in paths.values():
        console.print(f"  wrote {p}")


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``lasersteer`` command."""
    try:
        app(args=argv, standalone_mode=False)
    except LaserSteerError as exc:
        print(f"lasersteer: error: {exc}", file=sys.stderr)
        return 2
    except typer.Abort:
        print("lasersteer: error: aborted", file=sys.stderr)
        return 2
    except Exception as exc:  # click usage errors
        import click

        if isinstance(exc, click.ClickException):
            print(f"lasersteer: error: {exc.format_message()}", file=sys.stderr)
            return 2
        raise
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())


def run() -> None:
    """Console-script wrapper: exit with :func:`main`'s status."""
    sys.exit(main())
