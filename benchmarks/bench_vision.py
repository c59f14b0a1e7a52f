"""Vision benchmark (paper §II-A): the learned detector beside the classic rules, spot precision, latency.

    python benchmarks/bench_vision.py [--views 40] [--vocalfolds ../shared/data/vocalfolds] [--model MODEL]

Detection, each method on the same frames:
* the project's renderer (``make_scene``, seeds 1000.., 1-6 residues, 8-30 glints);
* domain-randomised views (``random_view``) from the training ranges but seeds never trained on
  (5000..), and from ``HELD_OUT_RANGES`` (seeds 6000..: a cooler light, darker exposure, a redder
  mucosa, fainter residues, harsher JPEG; never seen in training), with instruments and the tube,
  and from ``BRIGHT_RANGES`` (seeds 7000..: white residues in light strong enough to saturate
  much of them, as a glint is), and from ``SOFT_RANGES`` (seeds 7500..: every frame blurred after
  the sensor clipped it, sigma 1.5-3 px, so that glints are soft white blobs);
* real vocal-fold frames split by sequence: patient1/seq1 (lesion), patient1/seq2 (three lesion
  frames beside the tube), patient2/seq5 and patient2/seq6 (eight frames each with instruments
  and the tube and no lesion). Each heading says whether the model trained on that sequence,
  from the model's own record of its training sequences (the shipped one: patient1/seq1 only).
Matching at IoU >= 0.3 (Hungarian). A false region on a glint is an unmatched detection whose
pixels are at least 10 % glint; on an instrument, at least 30 % instrument. Real frames: IoU of the
union of detections against the union of lesion pixels (class 4), and unmatched detections.
Latency: full detection per 768x576 frame on one core, and the per-frame tracking loop.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import git_rev, machine, table  # noqa: E402

from lasersteer.regions import regions_to_labels  # noqa: E402
from lasersteer.sim.endoscope import make_scene  # noqa: E402
from lasersteer.sim.randomize import (BRIGHT_RANGES, HELD_OUT_RANGES, SOFT_RANGES, TRAIN_RANGES,  # noqa: E402
                                      random_view)
from lasersteer.vision.detect import DetectorConfig, detect_spot, find_spot  # noqa: E402
from lasersteer.vision.evaluate import match_regions  # noqa: E402
from lasersteer.vision.residues import detect  # noqa: E402
from lasersteer.vision.track import Tracker  # noqa: E402

METHODS = ("learned", "cnn", "classic")


def _model_for(method: str, model):
    """The --model given applies to the method of its kind (.npz: learned, .onnx: cnn)."""
    if model is None:
        return None
    from lasersteer.vision.cnn import CnnModel

    kind = "cnn" if isinstance(model, CnnModel) else "learned"
    return model if kind == method else None


def run(image: np.ndarray, config: DetectorConfig, model):
    """``detect`` as the default detector runs, with ``--model`` in place of the shipped model of
    its kind: a per-pixel model keeps the shipped U-Net's second opinion, as the default does."""
    m = _model_for(config.method, model)
    veto = None
    if m is not None and config.method == "learned":
        from lasersteer.vision.cnn import default_cnn

        veto = default_cnn()
    return detect(image, config, m, veto_model=veto)


def pct(ts, q):
    return f"{1e3 * np.percentile(ts, q):.1f}"


def false_on(found, det: np.ndarray, labels: np.ndarray, mask: np.ndarray, min_share: float) -> int:
    """Detections that are mostly not residue and at least ``min_share`` on ``mask``."""
    n = 0
    for r in found:
        own = det == r.id
        n += int((own & (labels > 0)).sum() < 0.3 * own.sum() and (own & mask).sum() >= min_share * own.sum())
    return n


def synthetic_rows(frames, model) -> list[list]:
    """frames: (image, labels, glints, instruments). One row per method."""
    rows = []
    for method in METHODS:
        ious, n_true, n_det, n_match, fp, fp_glint, fp_tool, t = [], 0, 0, 0, 0, 0, 0, []
        for image, labels, glints, tools in frames:
            t0 = time.perf_counter()
            found = run(image, DetectorConfig(method=method), model).regions
            t.append(time.perf_counter() - t0)
            det = regions_to_labels(found, labels.shape)
            m = match_regions(det, labels)
            ious += m.ious
            n_true, n_det, n_match, fp = n_true + m.n_true, n_det + m.n_detected, n_match + len(m.ious), \
                fp + m.false_positives
            fp_glint += false_on(found, det, labels, glints, 0.1)
            fp_tool += false_on(found, det, labels, tools, 0.3)
        rows.append([method, f"{n_match / max(n_true, 1):.3f}", f"{n_match / max(n_det, 1):.3f}",
                     f"{np.mean(ious) if ious else 0:.3f}", fp, fp_glint, fp_tool, pct(t, 50)])
    return rows


def rule_rows(frames, configs, model=None) -> list[list]:
    """frames: (label, image, truth labels, glints); configs: (name, DetectorConfig). One row per
    (frame set, config): the default detector beside the rule it replaced, in one run."""
    rows = []
    for label, items in frames:
        for name, config in configs:
            ious, n_true, n_match, fp, fp_glint, t = [], 0, 0, 0, 0, []
            for image, labels, glints in items:
                t0 = time.perf_counter()
                found = run(image, config, model).regions
                t.append(time.perf_counter() - t0)
                det = regions_to_labels(found, labels.shape)
                m = match_regions(det, labels)
                ious += m.ious
                n_true, n_match, fp = n_true + m.n_true, n_match + len(m.ious), fp + m.false_positives
                fp_glint += false_on(found, det, labels, glints, 0.1)
            rows.append([label, name, f"{n_match / max(n_true, 1):.3f}", f"{np.mean(ious) if ious else 0:.3f}", fp,
                         fp_glint, pct(t, 50)])
    return rows


def scaled(image: np.ndarray, f: float, labels: bool = False) -> np.ndarray:
    """``image`` at ``f`` times its size: a frame area-averaged down and linear up, labels nearest."""
    size = (int(round(image.shape[1] * f)), int(round(image.shape[0] * f)))
    interp = cv2.INTER_NEAREST if labels else (cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR)
    return cv2.resize(image, size, interpolation=interp)


def resized(view, f: float):
    """A view (image, labels, glints) at ``f`` times its size."""
    return scaled(view.image, f), scaled(view.labels, f, True), scaled(view.glints.astype(np.uint8), f, True) > 0


def real_resized_rows(root: Path, seqs, f: float, configs, model=None) -> list[list]:
    """Real frames resized by ``f``: union IoU and false regions, per (sequences, config)."""
    rows = []
    for name, config in configs:
        unions, fps, n_frames = [], 0, 0
        for seq in seqs:
            for p in sorted((root / "img" / seq).glob("*.png")):
                img = scaled(cv2.imread(str(p)), f)
                lab = cv2.imread(str(root / "annot" / seq / p.name), cv2.IMREAD_UNCHANGED)
                truth = scaled((lab == 4).astype(np.uint8), f, True) > 0
                det = regions_to_labels(run(img, config, model).regions, truth.shape)
                _, truth_lbl = cv2.connectedComponents(truth.astype(np.uint8), connectivity=8)
                fps += match_regions(det, truth_lbl).false_positives
                n_frames += 1
                if truth.any():
                    unions.append(((det > 0) & truth).sum() / max(((det > 0) | truth).sum(), 1))
        rows.append([" + ".join(seqs), name, n_frames, f"{np.mean(unions):.3f}" if unions else "-",
                     f"{fps / max(n_frames, 1):.2f}"])
    return rows


def real_rows(root: Path, seqs, model) -> tuple[list[list], dict]:
    rows, summary = [], {}
    for method in METHODS:
        unions, fps, n_frames, tool_iou = [], 0, 0, []
        for seq in seqs:
            for p in sorted((root / "img" / seq).glob("*.png")):
                img = cv2.imread(str(p))
                lab = cv2.imread(str(root / "annot" / seq / p.name), cv2.IMREAD_UNCHANGED)
                truth = lab == 4
                tools = np.isin(lab, (5, 6))
                d = run(img, DetectorConfig(method=method), model)
                det = regions_to_labels(d.regions, truth.shape)
                _, truth_lbl = cv2.connectedComponents(truth.astype(np.uint8), connectivity=8)
                m = match_regions(det, truth_lbl)
                fps += m.false_positives
                n_frames += 1
                if truth.any():
                    unions.append(((det > 0) & truth).sum() / max(((det > 0) | truth).sum(), 1))
                if tools.any() and method != "classic":
                    tool_iou.append((d.instruments & tools).sum() / max((d.instruments | tools).sum(), 1))
        summary[method] = (np.mean(unions) if unions else None, fps / max(n_frames, 1))
        rows.append([method, n_frames, f"{np.mean(unions):.3f}" if unions else "-", fps,
                     f"{fps / max(n_frames, 1):.2f}", f"{np.mean(tool_iou):.3f}" if tool_iou else "-"])
    return rows, summary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=40)
    ap.add_argument("--vocalfolds", type=Path,
                    default=Path(__file__).resolve().parents[2] / "shared" / "data" / "vocalfolds")
    ap.add_argument("--model", type=Path, default=None,
                    help="a detector model in place of the shipped one of its kind (a per-pixel .npz keeps "
                         "the shipped U-Net's second opinion, as the default does)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    model = None
    if args.model:
        from lasersteer.vision.learned import load_model

        model = load_model(args.model)
    print(f"machine: {machine()}, git {git_rev()}, one thread")
    rng = np.random.default_rng(0)
    ours = []
    for k in range(args.views):
        scene = make_scene(1000 + k, n_regions=int(rng.integers(1, 7)), n_glints=int(rng.integers(8, 31)))
        f = scene.render(None, laser="off", rng=rng)
        ours.append((f.image, f.labels, f.glints, np.zeros_like(f.glints)))
    sets = [("the project's renderer (seeds 1000..)", ours)]
    for name, ranges, base in (("randomised, training ranges, unseen seeds (5000..)", TRAIN_RANGES, 5000),
                               ("randomised, HELD-OUT ranges (6000..)", HELD_OUT_RANGES, 6000),
                               ("randomised, BRIGHT: white residues in strong light, never trained on (7000..)",
                                BRIGHT_RANGES, 7000),
                               ("randomised, SOFT: frames softened after clipping, sigma 1.5-3 px (7500..)",
                                SOFT_RANGES, 7500)):
        views = [random_view(base + k, ranges) for k in range(args.views)]
        sets.append((name, [(v.image, v.labels, v.glints, v.tools) for v in views]))
    for name, frames in sets:
        n_res = sum(int(lab.max()) for _, lab, _, _ in frames)
        print(f"\n{name}: {len(frames)} frames, {n_res} residues\n")
        print(table(["method", "recall", "precision", "mean IoU (matched)", "false regions", "false on glints",
                     "false on instruments", "detection ms (median)"], synthetic_rows(frames, model)))
    # The frame rules beside what they replaced, on the same frames in one run: a candidate mostly
    # saturated or partly on an instrument trusted where the second stage is sure (before: always
    # dropped), and frames of other sizes judged at the training frames' size (before: as they are).
    n_rule = max(args.views // 2, 1)
    bright = [random_view(7000 + k, BRIGHT_RANGES) for k in range(args.views)]
    held = [random_view(6000 + k, HELD_OUT_RANGES) for k in range(args.views)]
    plain = [random_view(5000 + k, TRAIN_RANGES) for k in range(n_rule)]
    print("\nThe frame rules beside what they replaced (learned method)\n")
    print(table(["frames", "detector", "recall", "mean IoU (matched)", "false regions", "false on glints",
                 "detection ms (median)"],
                rule_rows([("BRIGHT (7000..)", [(v.image, v.labels, v.glints) for v in bright]),
                           ("HELD-OUT (6000..)", [(v.image, v.labels, v.glints) for v in held])],
                          [("default", DetectorConfig()),
                           ("saturated = glint, on an instrument = dropped (before)",
                            DetectorConfig(sure_score=1.01))], model) +
                rule_rows([(f"training ranges (5000..) at {f:g}x ({int(round(768 * f))}x{int(round(576 * f))})",
                            [resized(v, f) for v in plain]) for f in (0.5, 0.75, 1.5, 2.0)],
                          [("default", DetectorConfig()),
                           ("judged as it is (before)", DetectorConfig(work_area_px=(1.0, 1e9)))], model)))
    if args.vocalfolds.exists():
        # Which sequences the model learnt from is read from the model itself, so a retrained model
        # can never be scored on its own training frames under a "never trained on" heading.
        from lasersteer.vision.learned import DEFAULT_MODEL_PATH, load_model

        from lasersteer.vision.cnn import DEFAULT_CNN_PATH

        used = [_model_for("learned", model) or load_model(DEFAULT_MODEL_PATH),
                _model_for("cnn", model) or load_model(DEFAULT_CNN_PATH)]
        trained = set().union(*(m.info.get("train_sequences", []) for m in used))

        def heading(seq: str, what: str) -> str:
            return f"{seq}, {what} ({'TRAINED ON: reference only' if seq in trained else 'never trained on'})"

        for name, seqs in ((heading("patient1/seq1", "lesion"), ["patient1/seq1"]),
                           (heading("patient1/seq2", "three lesion frames beside the tube"), ["patient1/seq2"]),
                           (heading("patient2/seq5", "instruments and tube, no lesion"), ["patient2/seq5"]),
                           (heading("patient2/seq6", "instruments and tube, no lesion"), ["patient2/seq6"])):
            rows, _ = real_rows(args.vocalfolds, seqs, model)
            print(f"\nReal frames, {name}\n")
            print(table(["method", "frames", "union IoU (lesion frames)", "false regions", "false regions per frame",
                         "instrument IoU"], rows))
        print("\nReal frames at twice their size (1024x1024), learned method\n")
        configs = [("default", DetectorConfig()), ("judged as it is (before)", DetectorConfig(work_area_px=(1.0, 1e9)))]
        print(table(["sequences", "detector", "frames", "union IoU (lesion frames)", "false regions per frame"],
                    real_resized_rows(args.vocalfolds, ["patient1/seq1"], 2.0, configs, model) +
                    real_resized_rows(args.vocalfolds, ["patient2/seq5", "patient2/seq6"], 2.0, configs, model)))
    # Spot precision.
    spot_err, miss = [], 0
    for k in range(60):
        scene = make_scene(3000 + k, n_regions=3)
        ys, xs = np.nonzero(scene.fov & ~scene.glints)
        for laser in ("aim", "surgical"):
            i = rng.integers(len(xs))
            true = (xs[i] + rng.uniform(-0.5, 0.5), ys[i] + rng.uniform(-0.5, 0.5))
            got = detect_spot(scene.render(true, laser=laser, rng=rng).image)
            if got is None:
                miss += 1
            else:
                spot_err.append(np.hypot(got[0] - true[0], got[1] - true[1]))
    e = np.array(spot_err)
    print("\nSpot (whole-frame search, 120 spots)\n")
    print(table(["RMS px", "p95 px", "missed"], [[f"{np.sqrt((e ** 2).mean()):.3f}", f"{np.percentile(e, 95):.3f}",
                                                  miss]]))
    # Latency on one core.
    scene = make_scene(7, n_regions=6, n_glints=15)
    frames = [scene.render((300 + i, 300 + 0.5 * i), offset_px=(0.3 * i, 0.1 * i), rng=rng).image for i in range(150)]
    t_det = {m: [] for m in METHODS}
    for f in frames[:20]:
        for m in METHODS:
            t0 = time.perf_counter()
            run(f, DetectorConfig(method=m), model)
            t_det[m].append(time.perf_counter() - t0)
    t_near, t_track = [], []
    for i, f in enumerate(frames):
        t0 = time.perf_counter()
        find_spot(f, (300 + i, 300 + 0.5 * i))
        t_near.append(time.perf_counter() - t0)
    tracker = Tracker(frames[0])
    for f in frames[1:]:
        t0 = time.perf_counter()
        tracker.update(f)
        t_track.append(time.perf_counter() - t0)
    print("\nLatency per 768x576 frame on one core, ms\n")
    print(table(["step", "median", "p95"], [
        ["full detection, learned", pct(t_det["learned"], 50), pct(t_det["learned"], 95)],
        ["full detection, cnn", pct(t_det["cnn"], 50), pct(t_det["cnn"], 95)],
        ["full detection, classic", pct(t_det["classic"], 50), pct(t_det["classic"], 95)],
        ["spot search near its last position", pct(t_near, 50), pct(t_near, 95)],
        ["tracking loop (spot + tissue shift + round-robin CSRT)", pct(t_track, 50), pct(t_track, 95)],
    ]))


if __name__ == "__main__":
    main()
