"""Reproduce the shipped residue detector from scratch (the ``train`` extra).

    python benchmarks/train_detector.py [--vocalfolds ../shared/data/vocalfolds] [--synthetic 300] [--native 80] [--seed 0]
        [--sequences patient1/seq1] [--radius MIN,MAX] [--soft SHARE] [--second-stage-of MODEL]
        [--stage2-extra 60] [--stage2-squash 2] [--out src/lasersteer/vision/models/detector.npz]

The shipped model's pixel stage was trained by an earlier version of this script (its pixel
sampling has changed since; the script is deterministic, but does not give that pixel stage
back). Its second stage is ``--second-stage-of MODEL`` (keep MODEL's pixel stage, fit only the
second stage again, from nothing: the shipped file itself gives it back) with the defaults: ``--stage2-extra 60`` softened and
60 small-residue views added to the second stage's material, each feature bounded by
``--stage2-squash 2`` (RESULTS.md, vision, 2026-12-18: soft-glint false regions 38 -> 5 on the
report seeds, the closed-loop bench unchanged).

Training material, split by sequence (never by frame: neighbouring frames are near copies):
the vocal-fold frames of patient1/seq1 (class 4 residue-like lesion, classes 5 and 6
instruments and the tube; ``--sequences`` names others), and ``--synthetic`` domain-randomised
views (:data:`lasersteer.sim.randomize.TRAIN_RANGES`). Validation (benchmarks/bench_vision.py):
patient1/seq2 and patient2 (never trained on), and synthetic views drawn from
:data:`HELD_OUT_RANGES` (never seen in training).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from lasersteer.vision.learned import DEFAULT_MODEL_PATH  # noqa: E402
from lasersteer.vision.train import annotated_frames, train_detector  # noqa: E402

# Adding patient2/seq5 (real instruments and the tube, no lesion) was measured (RESULTS.md, vision):
# its effect on the unseen sequences is smaller than the spread between training seeds, so the
# default stays seq1; `--sequences patient1/seq1,patient2/seq5` reproduces that experiment.
TRAIN_SEQUENCES = ("patient1/seq1",)


def training_arguments(description: str, out: Path) -> argparse.ArgumentParser:
    """The arguments of both training scripts (this one and train_cnn.py): the real material, the
    synthetic views, the seed and the model file."""
    ap = argparse.ArgumentParser(description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vocalfolds", type=Path, default=ROOT.parent / "shared" / "data" / "vocalfolds")
    ap.add_argument("--synthetic", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--native", type=int, default=80, help="views of the simulator's own renderer")
    ap.add_argument("--out", type=Path, default=out)
    ap.add_argument("--sequences", default=",".join(TRAIN_SEQUENCES),
                    help="real sequences to train on, comma-separated (default: %(default)s)")
    ap.add_argument("--radius", default=None, metavar="MIN,MAX",
                    help="residue radii of the randomised views in px (default: TRAIN_RANGES's)")
    ap.add_argument("--soft", type=float, default=0.0, metavar="SHARE",
                    help="share of the randomised views softened after clipping (ViewRanges.soft; default 0)")
    return ap


def view_ranges(radius_text: str | None, soft: float = 0.0):
    """The randomised views' ranges: TRAIN_RANGES, with ``--radius MIN,MAX`` and ``--soft`` if given."""
    from dataclasses import replace

    from lasersteer.sim.randomize import TRAIN_RANGES

    ranges = TRAIN_RANGES
    if radius_text:
        lo, hi = (float(v) for v in radius_text.split(","))
        ranges = replace(ranges, radius_px=(lo, hi))
    if soft:
        ranges = replace(ranges, soft=float(soft))
    return ranges


def real_frames(vocalfolds: Path, sequences_text: str) -> tuple[tuple[str, ...], list]:
    """(the sequences named, their annotated frames), from ``--sequences``."""
    sequences = tuple(q.strip() for q in sequences_text.split(",") if q.strip())
    real = []
    for seq in sequences:
        real += list(annotated_frames(vocalfolds / "img" / seq, vocalfolds / "annot" / seq))
    return sequences, real


def main() -> None:
    ap = training_arguments(__doc__, DEFAULT_MODEL_PATH)
    ap.add_argument("--per-class", type=int, default=1000)
    ap.add_argument("--second-stage-of", type=Path, default=None, metavar="MODEL",
                    help="keep MODEL's pixel stage and fit only its second stage again")
    ap.add_argument("--stage2-extra", type=int, default=60, metavar="N",
                    help="N softened and N small-residue views added to the second stage's material "
                         "(default: %(default)s, as shipped)")
    ap.add_argument("--stage2-squash", type=float, default=2.0, metavar="C",
                    help="each standardised feature enters the second stage as C tanh(z / C), bounding what "
                         "one feature can do; 0: linear (default: %(default)s, as shipped)")
    a = ap.parse_args()
    t0 = time.perf_counter()
    sequences, real = real_frames(a.vocalfolds, a.sequences)
    print(f"{len(real)} real frames ({', '.join(sequences)}), {a.synthetic} synthetic views")
    if a.second_stage_of is not None:
        from lasersteer.vision.learned import load_model
        from lasersteer.vision.train import refit_second_stage

        model = refit_second_stage(load_model(a.second_stage_of), real, synthetic=a.synthetic, native=a.native,
                                   seed=a.seed, ranges=view_ranges(a.radius, a.soft), extra_views=a.stage2_extra,
                                   squash=a.stage2_squash)
        model.info.update({"second_stage_refit_s": round(time.perf_counter() - t0, 1),
                           "train_sequences": sorted(set(model.info.get("train_sequences", [])) | set(sequences))})
        model.save(a.out)
        print(f"wrote {a.out}: {a.second_stage_of.name}'s pixel stage, second stage on {model.info['candidates']} "
              f"candidates, in {time.perf_counter() - t0:.0f} s")
        return
    model = train_detector(real, synthetic=a.synthetic, seed=a.seed, per_class=a.per_class, hidden=(48, 24),
                           native=a.native, ranges=view_ranges(a.radius, a.soft), stage2_extra=a.stage2_extra,
                           stage2_squash=a.stage2_squash)
    model.info.update({"name": "lasersteer default", "train_sequences": list(sequences),
                       "train_s": round(time.perf_counter() - t0, 1)})
    model.save(a.out)
    print(f"wrote {a.out} ({a.out.stat().st_size / 1024:.0f} KB) in {time.perf_counter() - t0:.0f} s; "
          f"{model.info['samples']} samples, {model.info['iterations']} iterations, "
          f"validation accuracy {model.info['validation_score']}")


if __name__ == "__main__":
    main()
