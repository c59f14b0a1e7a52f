"""Figures in the paper's style: the desired path in magenta over the image (Fig. 2, 4, 7)."""

from __future__ import annotations

import cv2
import numpy as np

from .planning.plan import Plan

__all__ = ["draw_plan"]

MAGENTA = (255, 0, 255)  # BGR
_SHIFT = 4  # sub-pixel drawing: coordinates in 1/16 px


def _poly(img, pts, color, thickness, closed=False):
    p = np.round(np.asarray(pts, float) * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(img, [p], closed, color, thickness, cv2.LINE_AA, _SHIFT)


def _dashed(img, pts, color, thickness, dash_px=6.0):
    from .geometry import resample_polyline

    dense = resample_polyline(pts, dash_px / 3)
    for i in range(0, len(dense) - 1, 6):
        _poly(img, dense[i : i + 4], color, thickness)


def _label(img, text, xy, color):
    x, y = int(round(xy[0])), int(round(xy[1]))
    cv2.circle(img, (x, y), 9, (255, 255, 255), -1, cv2.LINE_AA)
    cv2.circle(img, (x, y), 9, color, 1, cv2.LINE_AA)
    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.35, 1)
    cv2.putText(img, text, (x - tw // 2, y + th // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)


def draw_plan(plan: Plan, image: np.ndarray | None = None, performed: np.ndarray | None = None) -> np.ndarray:
    """Render ``plan`` over ``image`` (BGR uint8; a dark canvas when None) and return the BGR picture.

    Region outlines are yellow, scan segments solid magenta, transits dashed
    magenta, the keep-out zone (no-fire mask grown by d/2) red, node numbers in
    circles with the start as node 0. ``performed``
    (N, 2), if given, is drawn in green like the paper's Fig. 5.
    """
    w, h = plan.image_size
    if image is None:
        canvas = np.full((h, w, 3), 40, np.uint8)
    else:
        canvas = np.ascontiguousarray(image.copy())
        if canvas.ndim == 2:
            canvas = cv2.cvtColor(canvas, cv2.COLOR_GRAY2BGR)
    if plan.no_fire is not None:
        # The keep-out zone: hatched red, under everything else.
        for poly in getattr(plan.no_fire, "geoms", [plan.no_fire]):
            ring = np.round(np.asarray(poly.exterior.coords)).astype(np.int32)
            layer = canvas.copy()
            cv2.fillPoly(layer, [ring], (40, 40, 230))
            canvas[:] = cv2.addWeighted(layer, 0.45, canvas, 0.55, 0)
            _poly(canvas, np.asarray(poly.exterior.coords), (40, 40, 230), 1, closed=True)
    for r in plan.regions:
        _poly(canvas, r.contour, (0, 220, 255), 1, closed=True)
        for hole in r.holes:
            _poly(canvas, hole, (0, 220, 255), 1, closed=True)
    for s in plan.segments:
        if s.kind == "scan":
            if len(s.points) == 1:
                cv2.circle(canvas, tuple(int(v) for v in np.round(s.points[0])), 2, MAGENTA, -1, cv2.LINE_AA)
            else:
                _poly(canvas, s.points, MAGENTA, 1)
        else:
            _dashed(canvas, s.points, MAGENTA, 1)
    if performed is not None and len(performed) > 1:
        _poly(canvas, performed, (0, 200, 0), 1)
    _label(canvas, "0", plan.start, (255, 255, 0))
    for r in plan.regions:
        for node_id, p in zip(r.node_ids, r.nodes):
            _label(canvas, str(node_id), p, MAGENTA)
        cx, cy = r.centroid
        cv2.putText(canvas, f"R{r.id}", (int(cx) + 6, int(cy) - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    (0, 220, 255), 1, cv2.LINE_AA)
    return canvas


def error_figure(result, path):
    """Path-following error vs time (the paper's Fig. 6), written atomically as PNG.

    The error is the distance of the spot to the desired path, as in the run's metrics.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from .io import atomic_write

    from .geometry import distance_to_path
    from .sim.loop import steering_rows

    rows = steering_rows(result.trajectory)
    um = result.plan.mm_per_px * 1000.0
    t = np.array([r["t_s"] for r in rows])
    true_err = distance_to_path(result.plan.path, [[r["true_x"], r["true_y"]] for r in rows]) * um
    meas = np.array([[np.nan, np.nan] if r["measured_x"] is None else [r["measured_x"], r["measured_y"]]
                     for r in rows]).reshape(-1, 2)
    ok = ~np.isnan(meas[:, 0])
    meas_err = np.full(len(rows), np.nan)
    meas_err[ok] = distance_to_path(result.plan.path, meas[ok]) * um
    scan = np.array([r["laser"] == "surgical" for r in rows])
    fig, ax = plt.subplots(figsize=(8, 3.2), dpi=120)
    ax.plot(t, true_err, lw=0.6, color="tab:green", label="true spot to desired path")
    ax.plot(t, meas_err, lw=0.4, color="tab:purple", alpha=0.5, label="measured spot to desired path")
    if scan.any():
        ax.fill_between(t, 0, 1, where=scan, transform=ax.get_xaxis_transform(), color="tab:red", alpha=0.08,
                        lw=0, label="surgical laser on")
    ax.axhline(um, color="k", lw=0.6, ls="--", label="1 px (paper's threshold)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("error norm (µm)")
    m = result.metrics
    ax.set_title(f"{m['controller']} / {m['jacobian']} Jacobian: mean path error {m['mean_error_um']:.1f} µm")
    ax.legend(loc="upper right", fontsize=7)
    top = float(np.nanpercentile(true_err, 99.5)) * 1.2 if len(true_err) else 3 * um
    ax.set_ylim(0, max(1.5 * um, top))
    fig.tight_layout()
    buf = __import__("io").BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    with atomic_write(path, "wb") as fh:
        fh.write(buf.getvalue())
    from pathlib import Path

    return Path(path)


def write_video(result, path, fps: float = 25.0):
    """MP4 of the run: each frame with the plan and the path performed so far (imageio-ffmpeg)."""
    import os
    import tempfile
    from pathlib import Path

    import imageio.v2 as imageio

    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".mp4", dir=target.parent)
    os.close(fd)
    try:
        writer = imageio.get_writer(tmp, fps=fps, codec="libx264", quality=7, macro_block_size=16)
        trail = []
        for frame, row in zip(result.frames, result.trajectory):
            trail.append((row["true_x"], row["true_y"]))
            pic = draw_plan(result.plan, frame, np.array(trail))
            color = {"surgical": (0, 0, 255), "aim": (0, 200, 0)}.get(row["laser"], (128, 128, 128))
            cv2.putText(pic, f"t={row['t_s']:.2f}s {row['phase']} laser={row['laser']}", (10, 20),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.5, color, 1, cv2.LINE_AA)
            writer.append_data(pic[:, :, ::-1])
        writer.close()
        os.replace(tmp, target)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return target
