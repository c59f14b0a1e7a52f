"""The learned detector: a per-pixel classifier of residue, instrument/tube and tissue.

A small multilayer perceptron on :mod:`.features` (colour and texture relative to
the frame and to the surroundings, at several scales) gives every pixel three
probabilities: tissue, residue, instrument or tube. Inference is a few matrix
products in NumPy: no training library is needed to use a model. The model file
is a NumPy ``.npz`` archive (weights, the features' normalisation, and a JSON
record of what it was trained on). The shipped model lives beside this module
(``models/detector.npz``) and is reproduced from scratch by
``benchmarks/train_detector.py``; a lab trains its own with
``lasersteer train-detector`` (:mod:`.train`, the ``train`` extra).
"""

from __future__ import annotations

import json
from contextlib import nullcontext
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from ..errors import InputError
from .features import FEATURE_NAMES, WORK_SCALE, pixel_features

__all__ = ["PixelModel", "load_model", "default_model", "DEFAULT_MODEL_PATH", "CLASSES"]

#: The classes a model tells apart, in output order.
CLASSES = ("tissue", "residue", "instrument")

DEFAULT_MODEL_PATH = Path(__file__).with_name("models") / "detector.npz"
_CHUNK_ROWS = 16384


def candidate_scores(candidate, feats: np.ndarray) -> np.ndarray | None:
    """The second stage, a logistic model (mean, scale, weights, bias[, squash]), on candidates'
    feature rows: their confidence (0-1), or None without a second stage.

    ``squash`` c > 0: each standardised feature z enters as c * tanh(z / c), so that no feature,
    however far outside what the model learnt from, moves the logit by more than c * |w|.
    """
    if candidate is None or len(feats) == 0:
        return None
    m, sc, w, b = candidate[:4]
    # A second stage fitted before later features were added reads the ones it knows (new ones
    # are appended to the end).
    z = squashed((np.asarray(feats, float)[:, :len(w)] - m) / sc, float(candidate[4]) if len(candidate) > 4 else 0.0)
    return 1.0 / (1.0 + np.exp(-(z @ w + b)))


def squashed(z: np.ndarray, squash: float) -> np.ndarray:
    """Standardised features as the second stage reads them: c * tanh(z / c) for ``squash`` c > 0
    (each bounded by c), z itself for 0. The one definition training and inference share."""
    return squash * np.tanh(z / squash) if squash > 0 else z


@lru_cache(maxsize=1)
def _blas_controller():
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:  # pragma: no cover - a core dependency; without it BLAS keeps its threads
        return None
    return ThreadpoolController()


def _one_blas_thread():
    """BLAS on one thread for the network's small matrix products: a second thread saved nothing
    (156 against 162 ms a frame) but spun a second core for the whole detection (285 against
    178 ms of CPU a frame, 2026-12-18), which a loop answering frames beside it needs."""
    ctl = _blas_controller()
    return nullcontext() if ctl is None else ctl.limit(limits=1, user_api="blas")


@dataclass(frozen=True, eq=False)
class PixelModel:
    """Weights of the per-pixel classifier and how its inputs are normalised.

    mean, scale: (F,) feature normalisation; layers: [(W (in, out), b (out,)), ...], ReLU between
    layers, softmax at the end; info: what it was trained on (JSON-able).
    """

    mean: np.ndarray
    scale: np.ndarray
    layers: tuple[tuple[np.ndarray, np.ndarray], ...]
    info: dict = field(default_factory=dict)
    #: The second stage, on whole candidates: (mean, scale, weights, bias[, squash]) of a logistic
    #: model on :func:`lasersteer.vision.residues.candidate_features` (see :func:`candidate_scores`);
    #: None: a candidate's score is its mean residue probability.
    candidate: tuple | None = None

    def candidate_scores(self, feats: np.ndarray) -> np.ndarray | None:
        """Second-stage confidence (0-1) of each candidate's feature row, or None without a second stage."""
        return candidate_scores(self.candidate, feats)

    def probabilities(self, image: np.ndarray, full_size: bool = True) -> np.ndarray:
        """(H, W, 3) float32 class probabilities for a BGR uint8 frame (at its full size when
        ``full_size``, else at the working resolution)."""
        feats, lit = pixel_features(image, WORK_SCALE, with_lit=True)
        h, w, nf = feats.shape
        if nf != len(self.mean):
            raise InputError(f"the detector model expects {len(self.mean)} features, the frame gives {nf}; "
                             "the model was made by another lasersteer version: retrain it")
        # The normalisation folds into the first layer: one matrix product fewer per pixel.
        W0, b0 = self.layers[0]
        W0n = (W0 / self.scale[:, None]).astype(np.float32)
        b0n = (b0 - (self.mean / self.scale) @ W0).astype(np.float32)
        # Outside the lit view every feature is 0, so every such pixel gets the same answer: the
        # network runs on the lit pixels and on one zero row (a fifth to a third less work).
        lit_rows = lit.ravel()
        rows = np.concatenate([feats.reshape(-1, nf)[lit_rows], np.zeros((1, nf), np.float32)])
        x = np.empty((len(rows), self.layers[-1][0].shape[1]), np.float32)
        with _one_blas_thread():
            for i in range(0, len(rows), _CHUNK_ROWS):  # a block of rows stays in cache through every layer
                a = rows[i:i + _CHUNK_ROWS] @ W0n
                a += b0n
                for W, b in self.layers[1:]:
                    np.maximum(a, 0.0, out=a)
                    a = a @ W
                    a += b
                x[i:i + _CHUNK_ROWS] = a
        # The softmax over a few classes runs class by class on contiguous columns (a narrow
        # last axis makes NumPy's row reductions several times slower).
        z = np.ascontiguousarray(x.T)
        z -= z.max(axis=0)
        np.exp(z, out=z)
        z /= z.sum(axis=0)
        # Scattered back class by class (contiguous planes) and interleaved once.
        planes = []
        for zc in z:
            q = np.full(h * w, zc[-1], np.float32)
            q[lit_rows] = zc[:-1]
            planes.append(q.reshape(h, w))
        p = cv2.merge(planes)
        if full_size:
            H, W = image.shape[:2]
            p = cv2.resize(p, (W, H), interpolation=cv2.INTER_LINEAR)
        return p

    def save(self, path: str | Path) -> Path:
        """Write the model as ``.npz`` (atomically)."""
        import io

        from ..io import OutputSet

        arrays = {"mean": self.mean, "scale": self.scale, "n_layers": np.array(len(self.layers)),
                  "info": np.frombuffer(json.dumps(self.info).encode(), np.uint8)}
        for i, (W, b) in enumerate(self.layers):
            arrays[f"W{i}"], arrays[f"b{i}"] = W.astype(np.float32), b.astype(np.float32)
        if self.candidate is not None:
            cm, cs, cw, cb = self.candidate[:4]
            arrays.update(cand_mean=cm, cand_scale=cs, cand_w=cw, cand_b=np.array(cb))
            if len(self.candidate) > 4:
                arrays["cand_squash"] = np.array(float(self.candidate[4]))
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        with OutputSet() as out:
            out.bytes(path, buf.getvalue())
        return Path(path)


def load_model(path: str | Path):
    """Read a detector model: a :class:`PixelModel` written by :meth:`PixelModel.save` (``lasersteer
    train-detector``), or a convolutional one (``.onnx``, :func:`lasersteer.vision.cnn.load_cnn`)."""
    p = Path(path)
    if p.suffix.lower() == ".onnx":
        from .cnn import load_cnn

        return load_cnn(p)
    if not p.exists():
        raise InputError(f"detector model file not found: {p}; train one with 'lasersteer train-detector'")
    try:
        with np.load(p, allow_pickle=False) as z:
            n = int(z["n_layers"])
            layers = tuple((z[f"W{i}"].astype(np.float32), z[f"b{i}"].astype(np.float32)) for i in range(n))
            info = json.loads(bytes(z["info"]).decode())
            cand = None
            if "cand_w" in z:
                cand = (z["cand_mean"].astype(float), z["cand_scale"].astype(float), z["cand_w"].astype(float),
                        float(z["cand_b"]))
                if "cand_squash" in z:
                    cand += (float(z["cand_squash"]),)
            model = PixelModel(z["mean"].astype(np.float32), z["scale"].astype(np.float32), layers, info, cand)
    except (OSError, KeyError, ValueError, json.JSONDecodeError) as exc:
        raise InputError(f"{p} is not a lasersteer detector model ({exc}); train one with "
                         "'lasersteer train-detector'") from exc
    if len(model.mean) != len(FEATURE_NAMES) or model.layers[-1][0].shape[1] != len(CLASSES):
        raise InputError(f"{p} was made for other features or classes; retrain it with this lasersteer")
    return model


@lru_cache(maxsize=1)
def default_model() -> PixelModel:
    """The shipped model (trained by benchmarks/train_detector.py)."""
    return load_model(DEFAULT_MODEL_PATH)
