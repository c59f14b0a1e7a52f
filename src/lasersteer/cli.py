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

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Automatic laser steering for middle ear surgery (after So, Szewczyk & Tamadazte).")
console = Console()


def _parse_xy(text: str | None, what: str):
    if text is None:
        return None
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"{what} must be X,Y in pixels (e.g. 12.5,300), got {text!r}") from None
    return x, y


def plan_table(plan, labels: np.ndarray) -> Table:
    """Per-region coverage table of a plan against its label mask."""
    from .metrics import coverage_stats

    t = Table(title=f"plan: pattern {plan.pattern}, order {plan.order_method}")
    for col in ("region", "area px", "coverage %", "collateral %", "scan length / (area/d)"):
        t.add_column(col, justify="right")
    region_masks = _region_masks(plan, labels)
    for r in plan.regions:
        scans = [s.points for s in plan.segments if s.kind == "scan" and s.region == r.id]
        st = coverage_stats(region_masks[r.id], scans, plan.spot_diameter_px, healthy_mask=labels == 0)
        t.add_row(str(r.id), f"{r.area_px:.0f}", f"{100 * st.coverage:.2f}", f"{100 * st.collateral:.2f}",
                  f"{st.length_ratio:.2f}")
    return t


def _region_masks(plan, labels: np.ndarray) -> dict[int, np.ndarray]:
    import cv2

    out = {}
    for r in plan.regions:
        m = np.zeros(labels.shape[:2], np.uint8)
        cv2.fillPoly(m, [np.round(r.contour).astype(np.int32)], 1)
        for hole in r.holes:
            cv2.fillPoly(m, [np.round(hole).astype(np.int32)], 0)
        cv2.polylines(m, [np.round(r.contour).astype(np.int32)], True, 1)
        out[r.id] = (m > 0) & (labels != 0)
    return out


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
) -> None:
    """Plan the laser scan path of every region (paper §II-B, §II-C) and write it as JSON."""
    from .figures import draw_plan
    from .io import read_image, read_labels, write_png
    from .planning.plan import plan_scan

    frame = read_image(image)
    mask = read_labels(labels) if labels is not None else None
    result = plan_scan(frame, labels=mask, start=_parse_xy(start, "--start"), spot_diameter_px=spot_diameter,
                       mm_per_px=mm_per_px, pattern=pattern, order=order)
    result.save(out)
    if overlay is not None:
        write_png(overlay, draw_plan(result, frame))
    console.print(f"{len(result.regions)} regions, order {' '.join(map(str, result.order))}, "
                  f"scan {result.scan_length_px:.0f} px, transit {result.transit_length_px:.0f} px -> {out}")


@app.command()
def demo(
    out: Path = typer.Option(Path("out/demo"), "--out", help="Output folder."),
    seed: int = typer.Option(0, "--seed", help="Scene seed."),
    regions: int = typer.Option(5, "--regions", help="Number of regions in the built-in scene."),
    pattern: str = typer.Option("contour", "--pattern", help=f"Coverage pattern: {'|'.join(PATTERNS)}."),
) -> None:
    """Plan a built-in example scene and write plan.json, plan.png, image.png and labels.png."""
    from .figures import draw_plan
    from .io import write_png
    from .planning.plan import plan_scan
    from .sim.scene import example_scene

    image, labels, start = example_scene(seed, regions)
    result = plan_scan(image, labels=labels, start=start, pattern=pattern)
    out.mkdir(parents=True, exist_ok=True)
    write_png(out / "image.png", image)
    write_png(out / "labels.png", labels)
    result.save(out / "plan.json")
    write_png(out / "plan.png", draw_plan(result, image))
    console.print(plan_table(result, labels))
    console.print(f"order S = ({', '.join(map(str, result.order))}), transit {result.transit_length_px:.0f} px, "
                  f"scan {result.scan_length_px:.0f} px")
    for name in ("plan.json", "plan.png", "image.png", "labels.png"):
        console.print(f"  wrote {out / name}")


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
