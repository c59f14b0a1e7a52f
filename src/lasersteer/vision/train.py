"""Training the learned detector (the ``train`` extra: scikit-learn).

A training set is pixels sampled from annotated frames (a lab's own, or the
vocal-fold frames) and from domain-randomised synthetic views
(:func:`lasersteer.sim.randomize.random_view`): per frame, residue pixels,
instrument/tube pixels and tissue pixels, half of the tissue drawn where it is
whitest (the confusable part: pale folds, glints' rims, cords), and none within
a pixel of a residue's outline (where the label itself is uncertain). A small
MLP is fitted, and its weights are exported to :class:`.learned.PixelModel`,
which needs nothing but NumPy to run.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np

from ..errors import InputError, NotAvailableError
from .features import FEATURE_NAMES, WORK_SCALE, pixel_features
from .learned import CLASSES, PixelModel, squashed

__all__ = ["sample_pixels", "train_pixel_model", "annotated_frames", "train_detector", "train_candidate_stage",
           "candidate_material", "fit_candidate_stage", "refit_second_stage"]


def _small(mask: np.ndarray, shape_hw) -> np.ndarray:
    return cv2.resize(mask.astype(np.uint8), (shape_hw[1], shape_hw[0]), interpolation=cv2.INTER_NEAREST) > 0


def sample_pixels(image: np.ndarray, residue: np.ndarray, instrument: np.ndarray, rng: np.random.Generator,
                  per_class: int = 1500) -> tuple[np.ndarray, np.ndarray]:
    """(features (N, F), class (N,)) sampled from one annotated frame (masks at the frame's size)."""
    feats = pixel_features(image, WORK_SCALE)
    h, w, _ = feats.shape
    res = _small(residue, (h, w))
    ins = _small(instrument, (h, w)) & ~res
    lit = feats[..., FEATURE_NAMES.index("brightness / frame")] > 0.05
    k = np.ones((3, 3), np.uint8)
    edge = (cv2.dilate(res.astype(np.uint8), k) > 0) & ~(cv2.erode(res.astype(np.uint8), k) > 0)
    tissue = lit & ~res & ~ins & ~edge
    res = res & ~edge
    xs, ys = [], []
    for cls, mask in ((1, res), (2, ins)):
        idx = np.flatnonzero(mask)
        if len(idx):
            pick = rng.choice(idx, min(per_class, len(idx)), replace=False)
            xs.append(feats.reshape(-1, feats.shape[2])[pick])
            ys.append(np.full(len(pick), cls))
    idx = np.flatnonzero(tissue)
    if len(idx):
        white = feats[..., FEATURE_NAMES.index("whiteness - local 12")].reshape(-1)[idx]
        hard = idx[white >= np.percentile(white, 90)]
        pick = np.concatenate([rng.choice(idx, min(per_class, len(idx)), replace=False),
                               rng.choice(hard, min(per_class, len(hard)), replace=False)])
        xs.append(feats.reshape(-1, feats.shape[2])[pick])
        ys.append(np.zeros(len(pick), int))
    if not xs:
        return np.zeros((0, len(FEATURE_NAMES)), np.float32), np.zeros(0, int)
    return np.vstack(xs).astype(np.float32), np.concatenate(ys)


def train_pixel_model(X: np.ndarray, y: np.ndarray, weights: np.ndarray | None = None, hidden=(32, 16),
                      seed: int = 0, info: dict | None = None, max_iter: int = 60) -> PixelModel:
    """Fit the MLP (scikit-learn) and export it as a :class:`PixelModel`."""
    try:
        from sklearn.neural_network import MLPClassifier
    except ImportError as exc:
        raise NotAvailableError("training a detector needs the train extra: pip install 'lasersteer[train]'") from exc
    if len(np.unique(y)) < 3:
        missing = [CLASSES[c] for c in range(3) if c not in set(np.unique(y))]
        raise InputError(f"the training frames have no {', '.join(missing)} pixels; every class needs examples "
                         "(the synthetic views provide instruments and residues: keep --synthetic above 0)")
    mean = X.mean(axis=0)
    scale = X.std(axis=0) + 1e-6
    Xn = (X - mean) / scale
    if weights is not None:
        # MLPClassifier has no sample weights: repeat the heavier samples instead.
        reps = np.maximum(1, np.round(weights / weights.min()).astype(int))
        order = np.repeat(np.arange(len(y)), reps)
        Xn, y = Xn[order], y[order]
    clf = MLPClassifier(hidden_layer_sizes=tuple(hidden), activation="relu", alpha=1e-4, batch_size=512,
                        learning_rate_init=2e-3, max_iter=max_iter, early_stopping=True, n_iter_no_change=6,
                        random_state=seed)
    clf.fit(Xn, y)
    layers = tuple((W.astype(np.float32), b.astype(np.float32)) for W, b in zip(clf.coefs_, clf.intercepts_))
    meta = {"classes": list(CLASSES), "features": list(FEATURE_NAMES), "hidden": list(hidden), "seed": seed,
            "samples": int(len(y)), "iterations": int(clf.n_iter_), "validation_score": float(clf.best_validation_score_)
            if clf.best_validation_score_ is not None else None}
    meta.update(info or {})
    return PixelModel(mean.astype(np.float32), scale.astype(np.float32), layers, meta)


def candidate_material(model: PixelModel, frames) -> tuple[np.ndarray, np.ndarray]:
    """The second stage's training rows: the features (:func:`~.residues.candidate_features`) of the
    first stage's candidates on frames (image, residue mask, instrument mask), and their labels (1: at
    least half on residue, 0: under a tenth; the rest, and candidates under 20 px, are left out)."""
    from .residues import CANDIDATE_FEATURES, _components, candidate_features, pixel_stage

    X, y = [], []
    for image, residue, _ in frames:
        filled, p_res, p_ins, _, _ = pixel_stage(image, model)
        n, lab, stats, _ = _components(filled)
        if n <= 1:
            continue
        feats = candidate_features(image, lab, stats, p_res, p_ins)
        on = np.bincount(lab.ravel(), weights=np.asarray(residue, bool).ravel(), minlength=n) / \
            np.maximum(stats[:, cv2.CC_STAT_AREA], 1)
        for i in range(1, n):
            if stats[i, cv2.CC_STAT_AREA] < 20:
                continue
            if on[i] >= 0.5 or on[i] < 0.1:
                X.append(feats[i])
                y.append(int(on[i] >= 0.5))
    return np.array(X, float).reshape(-1, len(CANDIDATE_FEATURES)), np.array(y, int)


def fit_candidate_stage(X: np.ndarray, y: np.ndarray, seed: int = 0, squash: float = 0.0):
    """The second stage (mean, scale, weights, bias[, squash]): a balanced logistic model on
    standardised rows, each entering as ``squash`` * tanh(z / ``squash``) when ``squash`` > 0 (see
    :func:`.learned.candidate_scores`); None when the rows hold one class only."""
    try:
        from sklearn.linear_model import LogisticRegression
    except ImportError as exc:
        raise NotAvailableError("training a detector needs the train extra: pip install 'lasersteer[train]'") from exc
    if len(np.unique(y)) < 2:
        return None
    m, sc = X.mean(axis=0), X.std(axis=0) + 1e-6
    z = squashed((X - m) / sc, squash)
    clf = LogisticRegression(C=1.0, class_weight="balanced", max_iter=2000, random_state=seed)
    clf.fit(z, y)
    cand = (m, sc, clf.coef_[0].astype(float), float(clf.intercept_[0]))
    return cand + (float(squash),) if squash > 0 else cand


def train_candidate_stage(model: PixelModel, frames, seed: int = 0, squash: float = 0.0) -> PixelModel:
    """Fit the second stage (a logistic model on whole candidates) on frames (image, residue mask,
    instrument mask): a candidate at least half on residue is one, one under a tenth is not;
    ``squash``: see :func:`fit_candidate_stage`."""
    X, y = candidate_material(model, frames)
    cand = fit_candidate_stage(X, y, seed, squash)
    if cand is None:
        return model
    info = dict(model.info, candidates=int(len(y)), candidates_positive=int(y.sum()))
    return replace(model, candidate=cand, info=info)


def annotated_frames(images: str | Path, masks: str | Path, lesion_classes: Sequence[int] = (4,),
                     tool_classes: Sequence[int] = (5, 6)) -> Iterable[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """(name, image, residue mask, instrument mask) for every image under ``images`` with a mask of the
    same relative path under ``masks`` (an 8-bit label map; ``*_l.png`` style names are matched too)."""
    from ..io import read_image, read_labels

    root_i, root_m = Path(images), Path(masks)
    if not root_i.is_dir() or not root_m.is_dir():
        raise InputError(f"--images and --masks must be folders; got {root_i} and {root_m}")
    found = 0
    for p in sorted(root_i.rglob("*")):
        if p.suffix.lower() not in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"):
            continue
        rel = p.relative_to(root_i)
        cands = [root_m / rel, root_m / rel.with_suffix(".png")]
        m = next((c for c in cands if c.exists()), None)
        if m is None:
            continue
        image = read_image(p)
        lab = read_labels(m)
        if lab.shape != image.shape[:2]:
            raise InputError(f"mask {m} is {lab.shape[1]}x{lab.shape[0]} but its image is "
                             f"{image.shape[1]}x{image.shape[0]}")
        found += 1
        yield str(rel), image, np.isin(lab, list(lesion_classes)), np.isin(lab, list(tool_classes))
    if not found:
        raise InputError(f"no image under {root_i} has a mask of the same name under {root_m}")


def training_ranges(ranges=None):
    """(the randomised views' ranges, their name for the model's record): ``TRAIN_RANGES`` by default."""
    from ..sim.randomize import TRAIN_RANGES

    if ranges is None or ranges == TRAIN_RANGES:
        return TRAIN_RANGES, "TRAIN_RANGES"
    return ranges, repr(ranges)


def work_area_record(shapes) -> list[float]:
    """[smallest, largest] area (px) of the frames a model learns from: the sizes it can judge
    (``DetectorConfig.work_area_px`` reads it from the model)."""
    areas = [float(sh[0]) * float(sh[1]) for sh in shapes]
    return [min(areas), max(areas)]


def train_detector(real: Iterable[tuple[str, np.ndarray, np.ndarray, np.ndarray]] = (), synthetic: int = 200,
                   seed: int = 0, real_weight: float = 3.0, per_class: int = 1500, progress=None,
                   hidden=(32, 16), native: int = 0, ranges=None, stage2_extra: int | None = None,
                   stage2_squash: float = 2.0) -> PixelModel:
    """A detector trained on annotated frames and ``synthetic`` domain-randomised views (seeded).

    ``real`` yields (name, image, residue mask, instrument mask); each real pixel counts
    ``real_weight`` times a synthetic one (real frames are few, and what matters).
    ``native``: views of the simulator's own renderer in its own colours, added to the randomised
    ones (seeds from 500 000 on, never those the benchmarks score on). ``ranges``: the randomised
    views' :class:`~lasersteer.sim.randomize.ViewRanges` (default ``TRAIN_RANGES``).
    ``stage2_extra``, ``stage2_squash``: the second stage's extra views and squash, see
    :func:`refit_second_stage` (default: as the shipped model, a fifth of ``synthetic`` and 2).
    """
    from ..sim.randomize import native_view, random_view

    ranges, ranges_name = training_ranges(ranges)

    rng = np.random.default_rng(seed)
    Xs, ys, ws, names = [], [], [], []
    t0 = time.perf_counter()
    real_frames = []
    for name, image, res, ins in real:
        real_frames.append((image, res, ins))
        X, y = sample_pixels(image, res, ins, rng, per_class)
        Xs.append(X)
        ys.append(y)
        ws.append(np.full(len(y), real_weight))
        names.append(name)
    views = [lambda k=k: random_view(np.random.default_rng(seed * 100_003 + k), ranges)
             for k in range(synthetic)]
    views += [lambda k=k: native_view(500_000 + seed * 1_000 + k) for k in range(native)]
    shapes = [im.shape for im, _, _ in real_frames]
    for k, make in enumerate(views):
        v = make()
        shapes.append(v.image.shape)
        X, y = sample_pixels(v.image, v.labels > 0, v.tools, rng, per_class)
        Xs.append(X)
        ys.append(y)
        ws.append(np.ones(len(y)))
        if progress is not None:
            progress((k + 1) / max(len(views), 1))
    if not Xs:
        raise InputError("nothing to train on: give annotated frames or synthetic views")
    X, y, w = np.vstack(Xs), np.concatenate(ys), np.concatenate(ws)
    info = {"real_frames": names, "synthetic_views": synthetic, "synthetic_ranges": ranges_name,
            "work_area_px": work_area_record(shapes),
            "native_views": native,
            "real_weight": real_weight, "sampling_s": round(time.perf_counter() - t0, 1)}
    model = train_pixel_model(X, y, w, hidden=hidden, seed=seed, info=info)
    return refit_second_stage(model, real_frames, synthetic=synthetic, native=native, seed=seed, ranges=ranges,
                              extra_views=stage2_extra, squash=stage2_squash)


def refit_second_stage(model: PixelModel, real_frames, synthetic: int = 200, native: int = 0, seed: int = 0,
                       ranges=None, extra_views: int | None = None, squash: float = 2.0,
                       material_out: list | None = None) -> PixelModel:
    """``model`` with its second stage fitted again, on the material :func:`train_detector` gives it.

    ``real_frames``: (image, residue mask, instrument mask) of the annotated frames (or
    :func:`annotated_frames`' (name, image, residue mask, instrument mask)); ``synthetic``,
    ``native``, ``seed``, ``ranges``: as for :func:`train_detector` (the same seeds, so the views
    are the ones the pixel stage learnt from). The pixel stage is kept as it is: a change to the
    second stage's material is measured on one pixel stage, not mixed with a retraining's spread.

    ``extra_views``: that many views softened after clipping and as many with 5-12 px residues
    added to the material (default: a fifth of ``synthetic``); ``squash``: see
    :func:`fit_candidate_stage`; ``material_out``: a list that receives the second stage's frames
    (image, residue mask, instrument mask). Measured
    (RESULTS.md, vision, 2026-12-18): 60 views cut the soft-glint false regions from 26 to 4 on
    the development views, but a linear stage then leaned so hard on "texture inside" that a
    large mottled residue on the closed-loop bench fell from 0.999 to 0.43; with the variation
    split along and across the depth and the squash of 2 (shipped), 2 false regions and 0.986.
    """
    from ..sim.randomize import native_view, random_view

    ranges, _ = training_ranges(ranges)
    real_frames = [tuple(f[-3:]) for f in real_frames]
    # The second stage learns from the first stage's candidates on the same material (the synthetic
    # views drawn again from their seeds; real frames repeated, as they are few).
    # Two looks can be added for the second stage alone (it judges whole candidates, the pixel stage
    # keeps its material): frames softened after clipping, whose glints are soft white blobs without
    # a saturated core, and residues of 5-12 px radius, which such a glint resembles in size. Taught
    # the first without the second it drops small residues with the glints.
    n_extra = max(0, int(synthetic // 5 if extra_views is None else extra_views))
    soft = replace(ranges, soft=1.0, soft_sigma_px=(1.0, 3.0))
    small = replace(ranges, radius_px=(5.0, 12.0))
    views = [lambda k=k: random_view(np.random.default_rng(seed * 100_003 + k), ranges)
             for k in range(min(synthetic, 120))]
    views += [lambda k=k: native_view(500_000 + seed * 1_000 + k) for k in range(min(native, 60))]
    views += [lambda k=k: random_view(np.random.default_rng(seed * 100_003 + k), soft) for k in range(n_extra)]
    views += [lambda k=k: random_view(np.random.default_rng(seed * 100_003 + 1_000 + k), small)
              for k in range(n_extra)]
    stage2 = list(real_frames) * 3
    for make in views:
        v = make()
        stage2.append((v.image, v.labels > 0, v.tools))
    if material_out is not None:
        material_out.extend(stage2)
    model = train_candidate_stage(model, stage2, seed, squash)
    return replace(model, info=dict(model.info, stage2_soft_views=n_extra, stage2_small_views=n_extra,
                                    stage2_squash=float(squash)))
