"""Reproduce the shipped convolutional detector from scratch (the ``train-cnn`` extra: PyTorch, onnx).

    python benchmarks/train_cnn.py [--vocalfolds ../shared/data/vocalfolds] [--synthetic 300] [--native 80]
        [--steps 3000] [--seed 0] [--sequences patient1/seq1] [--out src/lasersteer/vision/models/detector_cnn.onnx]

The same material and split as benchmarks/train_detector.py (real patient1/seq1, synthetic views
from TRAIN_RANGES and the simulator's own renderer); validation in benchmarks/bench_vision.py on
the sequences and ranges never trained on. On this 2-core machine 3000 steps take about 20 min.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from lasersteer.vision.cnn import DEFAULT_CNN_PATH  # noqa: E402
from lasersteer.vision.train import annotated_frames  # noqa: E402
from lasersteer.vision.train_cnn import train_cnn_detector  # noqa: E402

TRAIN_SEQUENCES = ("patient1/seq1",)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vocalfolds", type=Path, default=ROOT.parent / "shared" / "data" / "vocalfolds")
    ap.add_argument("--synthetic", type=int, default=300)
    ap.add_argument("--native", type=int, default=80)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=DEFAULT_CNN_PATH)
    ap.add_argument("--sequences", default=",".join(TRAIN_SEQUENCES))
    a = ap.parse_args()
    sequences = tuple(q.strip() for q in a.sequences.split(",") if q.strip())
    t0 = time.perf_counter()
    real = []
    for seq in sequences:
        real += list(annotated_frames(a.vocalfolds / "img" / seq, a.vocalfolds / "annot" / seq))
    print(f"{len(real)} real frames ({', '.join(sequences)}), {a.synthetic} synthetic + {a.native} native views",
          flush=True)

    def progress(share, loss):
        print(f"  {100 * share:5.1f} %  loss {loss:.4f}  {time.perf_counter() - t0:.0f} s", flush=True)

    model = train_cnn_detector(real, synthetic=a.synthetic, native=a.native, seed=a.seed, steps=a.steps,
                               progress=progress)
    model.info.update({"name": "lasersteer cnn", "train_sequences": list(sequences),
                       "total_s": round(time.perf_counter() - t0, 1)})
    model.save(a.out)
    print(f"wrote {a.out} ({a.out.stat().st_size / 1024:.0f} KB) in {time.perf_counter() - t0:.0f} s; {model.info}")


if __name__ == "__main__":
    main()
