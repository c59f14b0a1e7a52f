"""Reading images and masks, writing outputs atomically.

Every writer goes through :func:`atomic_write` so that no half-written file is
ever left behind: data goes to a temporary file in the target folder, which is
renamed over the target only once complete.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

import cv2
import numpy as np

from .errors import ImageError, MaskError, OutputError

__all__ = ["read_image", "read_labels", "write_png", "write_json", "atomic_write", "as_color_image"]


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


def read_labels(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a label mask (8- or 16-bit, one channel) as an (H, W) integer array.

    A 3-channel PNG whose channels are equal (a grey mask saved as RGB) is accepted;
    a real colour image is refused, because its colours cannot be told apart from labels.
    """
    img = _read_raw(path, "label mask")
    if img.dtype not in (np.uint8, np.uint16):
        raise MaskError(f"label mask {path} has dtype {img.dtype}; save it as an 8- or 16-bit PNG")
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[:, :, :3]
        if not (np.array_equal(img[:, :, 0], img[:, :, 1]) and np.array_equal(img[:, :, 0], img[:, :, 2])):
            raise MaskError(
                f"label mask {path} is a colour image; save labels as a single-channel 8- or 16-bit PNG"
            )
        img = img[:, :, 0]
    return np.ascontiguousarray(img)


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "wb") -> Iterator[Any]:
    """Open a temporary file beside ``path``; rename it over ``path`` only on success."""
    target = Path(path)
    folder = target.parent if str(target.parent) else Path(".")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=folder)
    except OSError as exc:
        raise OutputError(f"cannot write into {folder}: {exc.strerror}; choose a writable output folder") from exc
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
        # mkstemp makes the file private (0600); an output file gets the usual permissions.
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_png(path: str | os.PathLike[str], image: np.ndarray) -> Path:
    """Encode ``image`` (uint8/uint16, BGR or grey) as PNG and write it atomically."""
    ok, buf = cv2.imencode(".png", image)
    if not ok:
        raise OutputError(f"could not encode a PNG for {path}")
    with atomic_write(path, "wb") as fh:
        fh.write(buf.tobytes())
    return Path(path)


def write_json(path: str | os.PathLike[str], data: Any | str) -> Path:
    """Write ``data`` (an object, or an already serialised string) as JSON atomically."""
    text = data if isinstance(data, str) else json.dumps(data, indent=2)
    with atomic_write(path, "w") as fh:
        fh.write(text)
        if not text.endswith("\n"):
            fh.write("\n")
    return Path(path)
