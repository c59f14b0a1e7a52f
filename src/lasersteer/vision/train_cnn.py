"""Training the convolutional detector (:mod:`.cnn`; the ``train-cnn`` extra: PyTorch and onnx).

The material is that of the per-pixel model (:func:`.train.train_detector`): annotated real
frames and domain-randomised synthetic views. Each frame becomes the network's input
(:func:`.cnn.cnn_input`, half size) and a label map at the same size: tissue, residue,
instrument, or *ignored* (outside the lit view, and a one-pixel band along every residue's
outline, where the annotation itself is uncertain). Training draws random crops with
flips, quarter turns, a rescale (residues of other sizes), a contrast change (another
camera's gamma) and noise; real frames are drawn ``real_weight`` times as often as a
synthetic view. The trained network is exported to ONNX, and the second stage is fitted
on its candidates exactly as for the per-pixel model.
"""

from __future__ import annotations

import io
import time
from typing import Iterable

import cv2
import numpy as np

from ..errors import InputError, NotAvailableError
from .cnn import CNN_CHANNELS, CnnModel, cnn_from_bytes, cnn_input

__all__ = ["train_cnn_detector", "label_map"]

IGNORE = 255


def label_map(residue: np.ndarray, instrument: np.ndarray, lit: np.ndarray) -> np.ndarray:
    """(h, w) uint8 training labels at the input's size: 0 tissue, 1 residue, 2 instrument, 255 ignored."""
    h, w = lit.shape

    def small(m):
        return cv2.resize(m.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0

    res, ins = small(residue), small(instrument)
    k = np.ones((3, 3), np.uint8)
    edge = (cv2.dilate(res.astype(np.uint8), k) > 0) & ~(cv2.erode(res.astype(np.uint8), k) > 0)
    y = np.zeros((h, w), np.uint8)
    y[ins] = 2
    y[res & ~ins] = 1
    y[edge & ~ins] = IGNORE
    y[~lit] = IGNORE
    return y


def _net(widths=(12, 24, 32, 48)):
    import torch
    from torch import nn

    def block(cin, cout):
        return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
                             nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))

    class UNet(nn.Module):
        def __init__(self):
            super().__init__()
            c = widths
            self.enc = nn.ModuleList([block(CNN_CHANNELS, c[0]), block(c[0], c[1]), block(c[1], c[2]),
                                      block(c[2], c[3])])
            self.dec = nn.ModuleList([block(c[3] + c[2], c[2]), block(c[2] + c[1], c[1]), block(c[1] + c[0], c[0])])
            self.head = nn.Conv2d(c[0], 3, 1)
            self.pool = nn.MaxPool2d(2)
            self.up = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False)

        def forward(self, x):
            skips = []
            for i, e in enumerate(self.enc):
                x = e(x if i == 0 else self.pool(x))
                skips.append(x)
            x = skips.pop()
            for d in self.dec:
                x = d(torch.cat([self.up(x), skips.pop()], dim=1))
            return self.head(x)

    return UNet()


def _augment(x: np.ndarray, y: np.ndarray, rng: np.random.Generator, crop: int):
    """One random crop (crop x crop) of a sample, rescaled, turned, flipped, with its contrast changed."""
    s = float(np.exp(rng.uniform(np.log(0.7), np.log(1.4))))
    _, h, w = x.shape
    src = int(round(crop / s))
    if src > min(h, w):
        src = min(h, w)
    y0 = int(rng.integers(0, h - src + 1))
    x0 = int(rng.integers(0, w - src + 1))
    xs = x[:, y0:y0 + src, x0:x0 + src].transpose(1, 2, 0)
    ys = y[y0:y0 + src, x0:x0 + src]
    xs = cv2.resize(xs, (crop, crop), interpolation=cv2.INTER_LINEAR).transpose(2, 0, 1)
    ys = cv2.resize(ys, (crop, crop), interpolation=cv2.INTER_NEAREST)
    k = int(rng.integers(0, 4))
    xs, ys = np.rot90(xs, k, axes=(1, 2)), np.rot90(ys, k)
    if rng.uniform() < 0.5:
        xs, ys = xs[:, :, ::-1], ys[:, ::-1]
    xs = np.array(xs, np.float32)
    lit = xs[3] > 0.5
    # A log ratio scales with the camera's gamma; a small per-channel offset is a white balance
    # that the median did not take out exactly.
    xs[:3] *= rng.uniform(0.7, 1.4)
    xs[:3] += rng.normal(0, 0.05, (3, 1, 1)).astype(np.float32)
    xs[:3] += rng.normal(0, rng.uniform(0, 0.04), xs[:3].shape).astype(np.float32)
    xs[:3, ~lit] = 0.0
    return xs, np.array(ys, np.int64)


def train_cnn_detector(real: Iterable[tuple[str, np.ndarray, np.ndarray, np.ndarray]] = (), synthetic: int = 300,
                       native: int = 80, seed: int = 0, real_weight: float = 3.0, steps: int = 3000,
                       batch: int = 12, crop: int = 128, widths=(12, 24, 32, 48), progress=None,
                       ranges=None) -> CnnModel:
    """A convolutional detector trained on annotated frames and seeded synthetic views; see the module docstring.

    ``real`` yields (name, image, residue mask, instrument mask); ``steps`` Adam steps of ``batch``
    crops of ``crop`` px (at the network's half size); ``ranges``: the randomised views'
    :class:`~lasersteer.sim.randomize.ViewRanges` (default ``TRAIN_RANGES``).
    """
    try:
        import torch
        from torch import nn
    except ImportError as exc:
        raise NotAvailableError("training the convolutional detector needs the train-cnn extra: "
                                "pip install 'lasersteer[train-cnn]'") from exc
    from ..sim.randomize import native_view, random_view
    from .train import train_candidate_stage, training_ranges, work_area_record

    ranges, ranges_name = training_ranges(ranges)

    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    samples, weights, names, real_frames, shapes = [], [], [], [], []

    def add(image, res, ins, wgt):
        shapes.append(image.shape)
        x = cnn_input(image)
        samples.append((x, label_map(res, ins, x[3] > 0.5)))
        weights.append(wgt)

    for name, image, res, ins in real:
        add(image, res, ins, real_weight)
        names.append(name)
        real_frames.append((image, res, ins))
    stage2 = [f for f in real_frames] * 3
    for k in range(synthetic):
        v = random_view(np.random.default_rng(seed * 100_003 + k), ranges)
        add(v.image, v.labels > 0, v.tools, 1.0)
        if k < 120:
            stage2.append((v.image, v.labels > 0, v.tools))
    for k in range(native):
        v = native_view(500_000 + seed * 1_000 + k)
        add(v.image, v.labels > 0, v.tools, 1.0)
        if k < 60:
            stage2.append((v.image, v.labels > 0, v.tools))
    if not samples:
        raise InputError("nothing to train on: give annotated frames or synthetic views")
    counts = np.zeros(3)
    for _, y in samples:
        counts += np.bincount(y[y != IGNORE].ravel(), minlength=3)[:3]
    if (counts == 0).any():
        raise InputError("the training material has no pixels of some class (tissue, residue, instrument)")
    # Rarer classes weigh more, tempered (square root) so that tissue's confusers still count.
    class_w = np.sqrt(counts.sum() / (3 * counts))
    p = np.array(weights) / np.sum(weights)
    t_data = time.perf_counter() - t0
    net = _net(widths)
    opt = torch.optim.AdamW(net.parameters(), lr=3e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=3e-3, total_steps=steps, pct_start=0.1)
    loss_fn = nn.CrossEntropyLoss(weight=torch.tensor(class_w, dtype=torch.float32), ignore_index=IGNORE)
    net.train()
    losses = []
    for step in range(steps):
        idx = rng.choice(len(samples), batch, p=p)
        xb, yb = zip(*(_augment(*samples[i], rng, crop) for i in idx))
        xb, yb = torch.from_numpy(np.stack(xb)), torch.from_numpy(np.stack(yb))
        loss = loss_fn(net(xb), yb)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss))
        if progress is not None and (step + 1) % 50 == 0:
            progress((step + 1) / steps, float(np.mean(losses[-50:])))
    net.eval()
    buf = io.BytesIO()
    dummy = torch.zeros(1, CNN_CHANNELS, 288, 384)
    torch.onnx.export(net, dummy, buf, input_names=["image"], output_names=["logits"],
                      dynamic_axes={"image": {2: "h", 3: "w"}, "logits": {2: "h", 3: "w"}}, opset_version=17,
                      dynamo=False)
    info = {"architecture": "unet", "widths": list(widths), "real_frames": names, "synthetic_views": synthetic,
            "work_area_px": work_area_record(shapes),
            "synthetic_ranges": ranges_name, "native_views": native, "real_weight": real_weight, "steps": steps,
            "batch": batch, "crop": crop, "seed": seed, "final_loss": round(float(np.mean(losses[-100:])), 4),
            "class_weights": [round(float(c), 3) for c in class_w], "data_s": round(t_data, 1),
            "train_s": round(time.perf_counter() - t0 - t_data, 1),
            "parameters": int(sum(q.numel() for q in net.parameters()))}
    model = cnn_from_bytes(buf.getvalue(), info=info, candidate=None)
    return train_candidate_stage(model, stage2, seed)
