"""Reproduce the shipped convolutional detector from scratch (the ``train-cnn`` extra: PyTorch, onnx).

    python benchmarks/train_cnn.py [--vocalfolds ../shared/data/vocalfolds] [--synthetic 300] [--native 80]
        [--steps 3000] [--seed 0] [--sequences patient1/seq1] [--out src/lasersteer/vision/models/detector_cnn.onnx]

The same material and split as benchmarks/train_detector.py (real patient1/seq1, synthetic views
from TRAIN_RANGES and the simulator's own renderer); validation in benchmarks/bench_vision.py on
the sequences and ranges never trained on. On this 2-core machine 3000 steps take about 20 min.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from lasersteer.vision.cnn import DEFAULT_CNN_PATH  # noqa: E402
from lasersteer.vision.train_cnn import train_cnn_detector  # noqa: E402
from train_detector import real_frames, training_arguments, view_ranges  # noqa: E402


def main() -> None:
    ap = training_arguments(__doc__, DEFAULT_CNN_PATH)
    ap.add_argument("--steps", type=int, default=3000)
    a = ap.parse_args()
    t0 = time.perf_counter()
    sequences, real = real_frames(a.vocalfolds, a.sequences)
    print(f"{len(real)} real frames ({', '.join(sequences)}), {a.synthetic} synthetic + {a.native} native views",
          flush=True)

    def progress(share, loss):
        print(f"  {100 * share:5.1f} %  loss {loss:.4f}  {time.perf_counter() - t0:.0f} s", flush=True)

    model = train_cnn_detector(real, synthetic=a.synthetic, native=a.native, seed=a.seed, steps=a.steps,
                               progress=progress, ranges=view_ranges(a.radius, a.soft))
    model.info.update({"name": "lasersteer cnn", "train_sequences": list(sequences),
                       "total_s": round(time.perf_counter() - t0, 1)})
    model.save(a.out)
    print(f"wrote {a.out} ({a.out.stat().st_size / 1024:.0f} KB) in {time.perf_counter() - t0:.0f} s; {model.info}")


if __name__ == "__main__":
    main()
