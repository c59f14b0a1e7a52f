"""Reading images and masks; writing outputs so that a command writes all of them or none.

Every writer stages its data in a temporary file beside the target, and the
targets are renamed into place only once every file of the command is staged
(:class:`OutputSet`). A failure half-way (an unwritable folder, a full disk, a
target that is a folder) removes what was staged and leaves no file behind.
"""

from __future__ import annotations

import contextlib
import csv
import io as _io
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import cv2
import numpy as np

from .errors import ImageError, MaskError, OutputError

__all__ = ["read_image", "read_labels", "write_png", "write_json", "atomic_write", "as_color_image",
           "OutputSet", "check_writable", "encode_png", "trajectory_csv", "TRAJECTORY_COLUMNS",
           "TRAJECTORY_UNITS", "write_run"]


def _read_raw(path: str | os.PathLike[str], what: str) -> np.ndarray:
    p = Path(path)
    if not p.exists():
        raise ImageError(f"{what} file not found: {p}; check the path")
    if p.is_dir():
        raise ImageError(f"{what} path is a folder, not an image file: {p}")
    data = np.fromfile(str(p), dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if img is None:
        raise ImageError(f"{what} file is not a readable image: {p}; give a PNG (or another format OpenCV reads)")
    return img


def as_color_image(image: np.ndarray, what: str = "image") -> np.ndarray:
    """Validate ``image`` as an (H, W, 3) uint8 BGR frame (OpenCV convention) and return it.

    BGRA images are converted (alpha dropped); a greyscale image raises ImageError,
    because residue and spot detection need colour, as does any other shape or dtype.
    """
    if not isinstance(image, np.ndarray):
        raise ImageError(f"{what} must be a numpy array, got {type(image).__name__}")
    if image.size == 0:
        raise ImageError(f"{what} is empty (shape {image.shape}); give a non-empty frame")
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise ImageError(f"{what} has dtype {image.dtype}; expected uint8 (or uint16) pixels")
    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):
        raise ImageError(f"{what} is greyscale; lasersteer needs the endoscope's colour frame (BGR/RGB), "
                         "since residues and the laser spot are told apart by colour")
    if image.ndim == 3 and image.shape[2] == 3:
        return image
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    raise ImageError(f"{what} has shape {image.shape}; expected (H, W), (H, W, 3) or (H, W, 4)")


def read_image(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a colour frame as an (H, W, 3) uint8 BGR array."""
    return as_color_image(_read_raw(path, "image"), f"image {path}")


def read_labels(path: str | os.PathLike[str], what: str = "label mask") -> np.ndarray:
    """Read a label mask (8- or 16-bit, one channel) as an (H, W) integer array.

    A 3-channel PNG whose channels are equal (a grey mask saved as RGB) is accepted;
    a real colour image is refused, because its colours cannot be told apart from labels.
    ``what`` names the mask in error messages ("no-fire mask", ...).
    """
    img = _read_raw(path, what)
    if img.dtype not in (np.uint8, np.uint16):
        raise MaskError(f"{what} {path} has dtype {img.dtype}; save it as an 8- or 16-bit PNG")
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[:, :, :3]
        if not (np.array_equal(img[:, :, 0], img[:, :, 1]) and np.array_equal(img[:, :, 0], img[:, :, 2])):
            raise MaskError(f"{what} {path} is a colour image; save it as a single-channel 8- or 16-bit PNG")
        img = img[:, :, 0]
    return np.ascontiguousarray(img)


# -- writing -------------------------------------------------------------------------------------

def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _stage(target: Path, keep_suffix: bool = False) -> tuple[int, str]:
    """A temporary file beside ``target`` (same file system, so the rename is atomic).

    ``keep_suffix``: the temporary name ends with the target's suffix too (an encoder that
    picks its container by the file name needs it)."""
    if target.is_dir():
        raise OutputError(f"output {target} is a folder; give a file name")
    folder = target.parent if str(target.parent) else Path(".")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        return tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp" + (target.suffix if keep_suffix else ""),
                                dir=folder)
    except OSError as exc:
        raise OutputError(f"cannot write into {folder}: {exc.strerror}; choose a writable output folder") from exc


class OutputSet:
    """The output files of one command: staged one by one, renamed into place together.

    ``with OutputSet() as out: out.text(path, ...); out.png(path, image)`` writes every
    file or, if anything fails before the block ends, none (the staged files are removed).
    Files get the usual permissions (0666 less the umask), not ``mkstemp``'s 0600.
    """

    def __init__(self) -> None:
        self._staged: list[tuple[str, Path]] = []
        self.paths: dict[str, Path] = {}

    def _add(self, target: Path, write: Callable[[Any], None], mode: str, key: str | None) -> Path:
        target = Path(target)
        fd, tmp = _stage(target)
        self._staged.append((tmp, target))
        try:
            with os.fdopen(fd, mode) as fh:
                write(fh)
        except OSError as exc:
            raise OutputError(f"cannot write {target}: {exc.strerror}; check the disk and the folder") from exc
        self.paths[key or target.stem] = target
        return target

    def bytes(self, path: str | os.PathLike[str], data: bytes, key: str | None = None) -> Path:
        """Stage ``data`` for ``path``."""
        return self._add(Path(path), lambda fh: fh.write(data), "wb", key)

    def text(self, path: str | os.PathLike[str], text: str, key: str | None = None) -> Path:
        """Stage ``text`` (UTF-8, a final newline added) for ``path``."""
        body = text if text.endswith("\n") else text + "\n"
        return self._add(Path(path), lambda fh: fh.write(body), "w", key)

    def json(self, path: str | os.PathLike[str], data: Any, key: str | None = None) -> Path:
        """Stage ``data`` as indented JSON (an already serialised string is written as it is)."""
        return self.text(path, data if isinstance(data, str) else json.dumps(data, indent=2), key)

    def png(self, path: str | os.PathLike[str], image: np.ndarray, key: str | None = None) -> Path:
        """Stage ``image`` (uint8/uint16, BGR or grey) as PNG."""
        return self.bytes(path, encode_png(image, path), key)

    def file(self, path: str | os.PathLike[str], produce: Callable[[str], None], key: str | None = None) -> Path:
        """Stage a file that a library writes by name (a video encoder): ``produce(tmp_path)``."""
        target = Path(path)
        fd, tmp = _stage(target, keep_suffix=True)
        os.close(fd)
        self._staged.append((tmp, target))
        produce(tmp)
        self.paths[key or target.stem] = target
        return target

    def commit(self) -> dict[str, Path]:
        """Rename every staged file over its target."""
        mode = 0o666 & ~_umask()
        try:
            for tmp, target in self._staged:
                os.chmod(tmp, mode)
                os.replace(tmp, target)
        except OSError as exc:
            self.abort()
            raise OutputError(f"cannot write {target}: {exc.strerror}") from exc
        self._staged.clear()
        return dict(self.paths)

    def abort(self) -> None:
        """Remove every staged file that was not renamed yet."""
        for tmp, _ in self._staged:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        self._staged.clear()

    def __enter__(self) -> "OutputSet":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.abort()


def check_writable(folder: str | os.PathLike[str]) -> Path:
    """Make sure ``folder`` exists (created if needed) and takes new files; raises OutputError.

    Commands that compute for minutes call this first, so that an unwritable output
    folder is said at once, not after the work.
    """
    p = Path(folder)
    if p.exists() and not p.is_dir():
        raise OutputError(f"output folder {p} is a file; give a folder")
    try:
        p.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".lasersteer-check.", dir=p)
        os.close(fd)
        os.unlink(tmp)
    except OSError as exc:
        raise OutputError(f"cannot write into {p}: {exc.strerror}; choose a writable output folder") from exc
    return p


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "wb") -> Iterator[Any]:
    """Open a temporary file beside ``path``; rename it over ``path`` only on success."""
    target = Path(path)
    fd, tmp = _stage(target)
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, target)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and not isinstance(exc, OutputError):
            raise OutputError(f"cannot write {target}: {exc.strerror}") from exc
        raise


def encode_png(image: np.ndarray, path: str | os.PathLike[str] = "image") -> bytes:
    """PNG bytes of ``image`` (uint8/uint16, BGR or grey)."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image))
    if not ok:
        raise OutputError(f"could not encode a PNG for {path}")
    return buf.tobytes()


def write_png(path: str | os.PathLike[str], image: np.ndarray) -> Path:
    """Encode ``image`` (uint8/uint16, BGR or grey) as PNG and write it atomically."""
    with OutputSet() as out:
        out.png(path, image)
    return Path(path)


def write_json(path: str | os.PathLike[str], data: Any | str) -> Path:
    """Write ``data`` (an object, or an already serialised string) as JSON atomically."""
    with OutputSet() as out:
        out.json(path, data)
    return Path(path)


# -- run records -----------------------------------------------------------------------------

#: One row per camera frame of a procedure (``trajectory.csv``); units in :data:`TRAJECTORY_UNITS`.
TRAJECTORY_COLUMNS = ("t_s", "frame", "phase", "region", "desired_x", "desired_y", "measured_x", "measured_y",
                      "true_x", "true_y", "laser", "tissue_dx", "tissue_dy", "injected", "detected", "laser_on_s", "knocked",
                      "missed", "laser_power")

TRAJECTORY_UNITS = {
    "t_s": "s, time of the frame since the procedure began",
    "frame": "frame index (0-based)",
    "phase": "identify | transit | scan | lost | paused | done | stopped",
    "region": "id of the region treated, empty on an inter-region transit",
    "desired_x": "px, reference on the desired path (image x, right)",
    "desired_y": "px, reference on the desired path (image y, down)",
    "measured_x": "px, spot as the vision measured it (empty when not found)",
    "measured_y": "px, spot as the vision measured it",
    "true_x": "px, the simulator's true spot (scoring only; the controller never reads it)",
    "true_y": "px, the simulator's true spot",
    "laser": "off | aim | surgical, the gate's decision for this frame",
    "tissue_dx": "px, the tissue's true shift since the first frame",
    "tissue_dy": "px, the tissue's true shift since the first frame",
    "injected": "faults the simulator injected in this frame (;-separated)",
    "detected": "faults the monitor reported in this frame (;-separated)",
    "laser_on_s": "s, how long the surgical laser was on during this frame (less than a period when an "
                  "interlock cut it, or the laser's deadman in a missed or late period)",
    "knocked": "the simulator knocked the spot at the start of this frame (scoring only)",
    "missed": "the controller missed this period (no command: the drive held the last one; "
              "SimConfig.missed_periods)",
    "laser_power": "share of the surgical laser's set power this frame, 0-1 (Command.laser_power: the "
                   "power follows the spot's speed; 0 unless surgical; empty in older recordings: full power)",
}


def trajectory_csv(rows: Iterable[dict]) -> str:
    """The rows as CSV text with :data:`TRAJECTORY_COLUMNS` (missing values empty)."""
    buf = _io.StringIO()
    wr = csv.DictWriter(buf, fieldnames=TRAJECTORY_COLUMNS, lineterminator="\n", extrasaction="ignore")
    wr.writeheader()
    for r in rows:
        wr.writerow({k: ("" if r.get(k) is None else r[k]) for k in TRAJECTORY_COLUMNS})
    return buf.getvalue()


def write_run(result, out_dir: str | os.PathLike[str], video: bool = False) -> dict[str, Path]:
    """Write a run's files into ``out_dir``, all of them or none.

    metrics.json, trajectory.csv, plan.json, labels.png (the raw label map, ids 0..n),
    labels_color.png (the same, colour-mapped to be seen), overlay.png (the paper's Fig. 5),
    error.png (its Fig. 6), dose.png when the run has a dose map, and video.mp4 with ``video``.
    ``result`` is a :class:`lasersteer.sim.loop.RunResult` (or anything with its fields).
    """
    from . import figures

    out = Path(out_dir)
    rows = result.trajectory
    arrays = figures.trajectory_arrays(rows)
    with OutputSet() as files:
        files.json(out / "metrics.json", result.metrics, key="metrics")
        files.text(out / "trajectory.csv", trajectory_csv(rows), key="trajectory")
        files.text(out / "plan.json", result.plan.to_json(), key="plan")
        files.png(out / "labels.png", result.labels.astype(np.uint8 if result.labels.max() < 256 else np.uint16),
                  key="labels")
        files.png(out / "labels_color.png", figures.label_picture(result.labels, result.first_frame),
                  key="labels_color")
        files.png(out / "overlay.png", figures.draw_run(result.plan, result.first_frame, arrays,
                                                      title=figures.run_title(result.metrics)), key="overlay")
        files.bytes(out / "error.png", figures.error_figure(result.plan, arrays, result.metrics), key="error")
        dose = getattr(result, "dose", None)
        if dose is not None:
            files.bytes(out / "dose.png", figures.dose_figure(dose, result.labels, result.plan), key="dose")
        if video:
            if result.frames is None:
                raise ValueError("video needs simulate(..., keep_frames=True)")
            files.file(out / "video.mp4", lambda tmp: figures.write_video(tmp, result.plan, result.frames, rows),
                       key="video")
    return files.paths
