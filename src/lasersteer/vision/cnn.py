"""The convolutional detector: a small U-Net run by onnxruntime (the ``cnn`` extra) or by OpenCV.

The same three classes as the per-pixel model (:mod:`.learned`: tissue, residue,
instrument or tube), but learned from the pixels' neighbourhoods instead of from
hand-made features. Its input is the frame at half size with every colour channel
taken as a log ratio to that channel's median over the lit view: the light's colour
and level (white balance, exposure) cancel out, and what is left is how a pixel
stands out from the tissue around it, the thing a residue and a pale fold differ in.

A model is one ``.onnx`` file; the second stage (the logistic model on whole
candidates, see :func:`lasersteer.vision.train.train_candidate_stage`) and the
record of what it was trained on travel in its metadata. Training needs PyTorch
(:mod:`.train_cnn`, the ``train-cnn`` extra); running needs onnxruntime (the ``cnn`` extra), or
nothing beyond the core install: without onnxruntime, OpenCV's own ONNX runner (``cv2.dnn``)
gives the same probabilities (to 1e-5), about a fifth slower.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from .detect import channel_max
from .learned import candidate_scores

__all__ = ["CnnModel", "cnn_input", "load_cnn", "default_cnn", "DEFAULT_CNN_PATH", "CNN_SCALE", "CNN_CHANNELS"]

#: The network sees the frame at this share of its resolution (the outline is refined at full size).
CNN_SCALE = 0.5
#: Input channels: log(B, G, R / frame median), the lit-view mask.
CNN_CHANNELS = 4
#: The network downsamples three times: inputs are padded to a multiple of this.
_MULTIPLE = 8
#: Half the side of the input on which a network's reach is measured (reach up to this).
_REACH_PROBE = 128

DEFAULT_CNN_PATH = Path(__file__).with_name("models") / "detector_cnn.onnx"


def cnn_input(image: np.ndarray, scale: float = CNN_SCALE) -> np.ndarray:
    """(CNN_CHANNELS, h, w) float32 network input of a BGR uint8 frame at ``scale`` of its size."""
    img = image if scale == 1.0 else cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    f = img.astype(np.float32) * (1.0 / 255.0)
    lit = channel_max(f) > 0.06
    if lit.sum() < 100:
        lit = np.ones_like(lit)
    out = np.empty((CNN_CHANNELS,) + lit.shape, np.float32)
    sub = f[::3, ::3][lit[::3, ::3]]
    med = np.median(sub, axis=0) if len(sub) else np.full(3, 0.5, np.float32)
    for c in range(3):
        np.log((f[..., c] + 0.01) / (float(med[c]) + 0.01), out=out[c])
    np.clip(out[:3], -3.0, 3.0, out=out[:3])
    out[:3, ~lit] = 0.0
    out[3] = lit
    return out


@dataclass(frozen=True, eq=False)
class CnnModel:
    """An onnxruntime session of the U-Net, with the same interface as :class:`.learned.PixelModel`."""

    session: object
    info: dict = field(default_factory=dict)
    candidate: tuple | None = None  # as PixelModel.candidate
    onnx_bytes: bytes = b""

    def candidate_scores(self, feats: np.ndarray) -> np.ndarray | None:
        """Second-stage confidence (0-1) of each candidate's feature row, or None without a second stage."""
        return candidate_scores(self.candidate, feats)

    def _run(self, x: np.ndarray) -> np.ndarray:
        """(h, w, 3) probabilities of a (CNN_CHANNELS, h, w) input (padded to the network's multiple)."""
        _, h, w = x.shape
        ph, pw = (-h) % _MULTIPLE, (-w) % _MULTIPLE
        if ph or pw:
            x = np.pad(x, ((0, 0), (0, ph), (0, pw)))
        logits = self.session.run(None, {"image": np.ascontiguousarray(x[None])})[0][0, :, :h, :w]
        logits = logits - logits.max(axis=0, keepdims=True)
        e = np.exp(logits)
        return np.ascontiguousarray((e / e.sum(axis=0, keepdims=True)).transpose(1, 2, 0))

    @cached_property
    def reach_px(self) -> int:
        """How far (pixels of the network's input) one input pixel can change the output: measured
        once by an impulse on a random input, since a lab's own network may be built otherwise."""
        n = 2 * _REACH_PROBE
        rng = np.random.default_rng(0)
        x = rng.normal(0.0, 0.5, (CNN_CHANNELS, n, n)).astype(np.float32)
        x[3] = 1.0
        base = self._run(x)
        x[:3, n // 2, n // 2] += 3.0
        ys, xs = np.nonzero(np.abs(self._run(x) - base).max(axis=2) > 0)
        if len(xs) == 0:
            return 0
        return int(max(np.abs(xs - n // 2).max(), np.abs(ys - n // 2).max()))

    def probabilities(self, image: np.ndarray, full_size: bool = True, boxes=None) -> np.ndarray:
        """(H, W, 3) float32 class probabilities for a BGR uint8 frame (full size when ``full_size``).

        ``boxes``: (x, y, w, h) pixel windows (full size only): the map is made only there (zeros
        elsewhere), each window run with the network's whole reach round it, so that inside the
        windows it equals the whole frame's map (to float rounding). A second opinion on a few
        candidates costs a share of the frame's time; where the windows would cover most of the
        frame, the whole frame is run.
        """
        x = cnn_input(image)
        H, W = image.shape[:2]
        if boxes is not None and full_size:
            windows = self._windows(boxes, x.shape[1:], (H, W))
            if windows is not None:
                out = np.zeros((H, W, 3), np.float32)
                for (y0, y1, x0, x1), (cy0, cy1, cx0, cx1) in windows:
                    p = cv2.resize(self._run(x[:, y0:y1, x0:x1]), None, fx=2.0, fy=2.0,
                                   interpolation=cv2.INTER_LINEAR)
                    # Only the window's core is the whole frame's map: its margin is not (and
                    # bilinear upsampling reads one input pixel beyond the core, which the
                    # margin covers).
                    Y0, X0, Y1, X1 = 2 * cy0, 2 * cx0, min(H, 2 * cy1), min(W, 2 * cx1)
                    out[Y0:Y1, X0:X1] = p[Y0 - 2 * y0:Y1 - 2 * y0, X0 - 2 * x0:X1 - 2 * x0]
                return out
        p = self._run(x)
        if full_size:
            p = cv2.resize(p, (W, H), interpolation=cv2.INTER_LINEAR)
        return p

    def _windows(self, boxes, hw_in: tuple[int, int], hw_full: tuple[int, int]):
        """Windows of the network's input that cover ``boxes`` (full-size x, y, w, h), each as
        ((y0, y1, x0, x1) run, (y0, y1, x0, x1) core): the core holds its boxes, the run has the
        network's reach round the core, on its downsampling grid; None where running the whole
        frame is cheaper."""
        h, w = hw_in
        H, W = hw_full
        if H != 2 * h or W != 2 * w or CNN_SCALE != 0.5 or self.reach_px >= _REACH_PROBE - 1:
            return None
        m = self.reach_px + 2

        def run_of(core):
            y0, y1, x0, x1 = core
            return (max(0, (y0 - m) // _MULTIPLE * _MULTIPLE), min(h, -(-(y1 + m) // _MULTIPLE) * _MULTIPLE),
                    max(0, (x0 - m) // _MULTIPLE * _MULTIPLE), min(w, -(-(x1 + m) // _MULTIPLE) * _MULTIPLE))

        def area(r):
            return (r[1] - r[0]) * (r[3] - r[2])

        cores = [[int(by) // 2, int(np.ceil(by + bh)) // 2 + 1, int(bx) // 2, int(np.ceil(bx + bw)) // 2 + 1]
                 for bx, by, bw, bh in boxes]
        merged = True
        while merged:
            # Two windows become one where the one costs no more than the two: overlapping runs
            # are each paid for in full, and one bounding window round two far corners of the
            # frame would run most of it (six residues ran 81-92 % of the frame as one window).
            merged = False
            for i in range(len(cores)):
                for j in range(i + 1, len(cores)):
                    a, b = cores[i], cores[j]
                    both = [min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3])]
                    if area(run_of(both)) <= area(run_of(a)) + area(run_of(b)):
                        cores[i] = both
                        del cores[j]
                        merged = True
                        break
                if merged:
                    break
        runs = [run_of(c) for c in cores]
        # Each run has a fixed cost beside its pixels (measured: 0.92 of the frame in windows took
        # 0.87 of its time); past 0.9 the whole frame is run.
        if sum(area(r) for r in runs) > 0.9 * h * w:
            return None
        return [(r, tuple(c)) for r, c in zip(runs, cores)]

    def save(self, path: str | Path) -> Path:
        """Write the model as ``.onnx`` with its record and second stage in the metadata (atomically)."""
        import onnx

        from ..io import OutputSet

        m = onnx.load_from_string(self.onnx_bytes)
        del m.metadata_props[:]
        meta = {"lasersteer_info": json.dumps(self.info)}
        if self.candidate is not None:
            cm, cs, cw, cb = self.candidate[:4]
            squash = {"squash": float(self.candidate[4])} if len(self.candidate) > 4 else {}
            meta["lasersteer_candidate"] = json.dumps({"mean": list(map(float, cm)), "scale": list(map(float, cs)),
                                                       "w": list(map(float, cw)), "b": float(cb), **squash})
        for k, v in meta.items():
            p = m.metadata_props.add()
            p.key, p.value = k, v
        with OutputSet() as out:
            out.bytes(path, m.SerializeToString())
        return Path(path)


class _OpenCvSession:
    """OpenCV's own ONNX runner (cv2.dnn, in the core install) behind onnxruntime's interface:
    the same outputs (to 1e-5), about a fifth slower; used when onnxruntime is not installed."""

    def __init__(self, data: bytes):
        self._net = cv2.dnn.readNetFromONNX(np.frombuffer(data, np.uint8))
        self._meta = _onnx_metadata(data)

    def run(self, _outputs, feeds: dict):
        self._net.setInput(np.ascontiguousarray(feeds["image"], np.float32))
        return [self._net.forward()]

    def get_modelmeta(self):
        return type("Meta", (), {"custom_metadata_map": self._meta})()

    def get_inputs(self):
        return [type("Input", (), {"name": "image", "shape": [1, CNN_CHANNELS, "h", "w"]})()]


def _onnx_metadata(data: bytes) -> dict:
    """The metadata_props of a serialised ONNX model, read without the onnx package: they are
    field 14 of the ModelProto message, each a StringStringEntryProto (key 1, value 2)."""

    def varint(buf, i):
        shift = result = 0
        while True:
            b = buf[i]
            i += 1
            result |= (b & 0x7F) << shift
            if b < 0x80:
                return result, i
            shift += 7

    def fields(buf):
        i = 0
        while i < len(buf):
            key, i = varint(buf, i)
            num, wire = key >> 3, key & 7
            if wire == 0:
                _, i = varint(buf, i)
            elif wire == 1:
                i += 8
            elif wire == 5:
                i += 4
            elif wire == 2:
                ln, i = varint(buf, i)
                yield num, buf[i:i + ln]
                i += ln
            else:
                raise ValueError(f"unexpected protobuf wire type {wire}")

    out = {}
    for num, val in fields(data):
        if num == 14:
            entry = dict(fields(val))
            out[entry.get(1, b"").decode()] = entry.get(2, b"").decode()
    return out


def _session(data: bytes):
    try:
        import onnxruntime as ort
    except ImportError:
        return _OpenCvSession(data)
    so = ort.SessionOptions()
    # One core, as the benchmarks measure it; the control loop owns the other.
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    return ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])


def cnn_from_bytes(data: bytes, info: dict | None = None, candidate=None) -> CnnModel:
    """A :class:`CnnModel` from a serialised ONNX graph (its metadata is read unless given)."""
    try:
        sess = _session(data)
    except Exception as exc:  # onnxruntime raises its own types for a bad graph
        raise InputError(f"not an ONNX detector model ({exc}); train one with benchmarks/train_cnn.py") from exc
    meta = sess.get_modelmeta().custom_metadata_map
    if info is None:
        info = json.loads(meta.get("lasersteer_info", "{}"))
    if candidate is None and "lasersteer_candidate" in meta:
        c = json.loads(meta["lasersteer_candidate"])
        candidate = (np.array(c["mean"]), np.array(c["scale"]), np.array(c["w"]), float(c["b"]))
        if "squash" in c:
            candidate += (float(c["squash"]),)
    inp = sess.get_inputs()[0]
    if inp.name != "image" or inp.shape[1] != CNN_CHANNELS:
        raise InputError(f"the ONNX model takes {inp.name!r} {inp.shape}, not a lasersteer detector's "
                         f"'image' [1, {CNN_CHANNELS}, h, w]; retrain it with this lasersteer")
    return CnnModel(sess, info, candidate, data)


def load_cnn(path: str | Path) -> CnnModel:
    """Read a convolutional detector (``.onnx``) written by :meth:`CnnModel.save`."""
    p = Path(path)
    if not p.exists():
        raise InputError(f"detector model file not found: {p}; train one with benchmarks/train_cnn.py")
    return cnn_from_bytes(p.read_bytes())


@lru_cache(maxsize=1)
def default_cnn() -> CnnModel:
    """The shipped convolutional detector (trained by benchmarks/train_cnn.py)."""
    return load_cnn(DEFAULT_CNN_PATH)
