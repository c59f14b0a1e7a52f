"""The laser spot under other looks: whole-frame and near searches, aiming and surgical beam, and
frames with no spot, for every look of :data:`lasersteer.sim.randomize.LOOKS` and the renderer's own.

    python benchmarks/bench_spot.py [--seeds 1000-1039] [--looks none,train-raw,...] [--colour auto|green]
                                    [--jobs 2]

Per seed and look: the closed loop's scene (:func:`lasersteer.sim.loop.sim_scene`, the Panda's
frame) with the aiming spot at a random tissue pixel, the aiming spot at a random residue pixel,
the surgical spot at a random residue pixel (where the loop lases; never on a glint), and a frame
with no spot; each spot is searched over the whole frame and near its position (within 4 px, as
a tracker searches). Found: within 1.5 px of the true centre; wrong: a spot elsewhere;
false: a spot claimed in a frame with none. ``--colour``: the detector's ``spot_colour`` (a lab
that knows its beam's colour gives it; 'auto' tries all three).

Tracked (``--tracked``): per seed and look, the spot as a tracker follows it
(:class:`lasersteer.vision.SpotTracker`): the aiming spot starts on tissue 20-60 px from a random
residue pixel, crosses to it at 2-6 px a frame, the surgical beam comes on there and scans on at
0.5-1.5 px a frame for 12 frames, then the laser goes off for 4 frames (the spot hidden). Per
frame with the surgical beam: found / missed / wrong, and the frames without a spot in which one
is claimed, for the tracker with its memory of the tissue and without it (the beam's colour only),
on the same frames.

Development seeds of the spot's tests: 0-39 (RESULTS.md, vision, 2026-12-24); report on others.
"""

from __future__ import annotations

import argparse
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import git_rev, machine, table  # noqa: E402

#: (beam, where it lies): the aiming beam on tissue and on a residue, the surgical beam on a
#: residue (where the loop lases: a white residue in strong light clips the spot's core).
SPOTS = (("aim", "tissue"), ("aim", "residue"), ("surgical", "residue"))
KEYS = tuple(f"{laser} on {where}, {mode}" for laser, where in SPOTS for mode in ("whole frame", "near"))


def _parse_seeds(text: str) -> list[int]:
    lo, _, hi = text.partition("-")
    return list(range(int(lo), int(hi or lo) + 1))


def run_look(look: str, seeds: list[int], colour: str) -> dict:
    """Counts (found, missed, wrong) per search, false spots in spotless frames and the found spots' errors."""
    from lasersteer.sim.family import make_drive
    from lasersteer.sim.loop import SimConfig, sim_scene
    from lasersteer.vision.detect import DetectorConfig, find_spot

    config = DetectorConfig(spot_colour=colour)
    counts = {k: [0, 0, 0] for k in KEYS}
    false_whole = false_near = 0
    errors = []
    for seed in seeds:
        cfg = SimConfig(seed=seed, n_regions=3 + seed % 3, look=None if look == "none" else look)
        scene, camera = sim_scene(cfg, make_drive(None, cfg.plant, cfg.plant.size_wh))
        rng = np.random.default_rng(seed + 99)
        tissue = np.nonzero(scene.fov & ~scene.glints & (scene.labels == 0))
        residue = np.nonzero(scene.fov & ~scene.glints & (scene.labels > 0))
        for laser, where in SPOTS:
            ys, xs = tissue if where == "tissue" else residue
            i = rng.integers(len(xs))
            xy = np.array([xs[i] + rng.uniform(-0.5, 0.5), ys[i] + rng.uniform(-0.5, 0.5)])
            frame = scene.render(xy, laser=laser, rng=rng)
            image = camera(frame.image, frame.fov)
            for mode in ("whole frame", "near"):
                near = None if mode == "whole frame" else xy + rng.uniform(-4, 4, 2)
                m = find_spot(image, near=near, config=config)
                c = counts[f"{laser} on {where}, {mode}"]
                if m is None:
                    c[1] += 1
                elif np.hypot(*(np.asarray(m.xy) - xy)) <= 1.5:
                    c[0] += 1
                    errors.append(float(np.hypot(*(np.asarray(m.xy) - xy))))
                else:
                    c[2] += 1
        frame = scene.render(None, laser="off", rng=rng)
        image = camera(frame.image, frame.fov)
        ys, xs = tissue
        j = rng.integers(len(xs))
        false_whole += find_spot(image, config=config) is not None
        false_near += find_spot(image, near=(xs[j], ys[j]), config=config) is not None
    return {"counts": counts, "false": (false_whole, false_near), "errors": errors}


def _step_towards(xy, goal, step):
    v = goal - xy
    n = float(np.hypot(*v))
    return goal.copy() if n <= step else xy + v * (step / n)


def run_tracked(look: str, seeds: list[int], colour: str) -> dict:
    """Per tracker variant: [found, missed, wrong] over the surgical frames, false claims over the
    spotless frames, and the found spots' errors (px)."""
    from lasersteer.sim.family import make_drive
    from lasersteer.sim.loop import SimConfig, sim_scene
    from lasersteer.vision.detect import DetectorConfig
    from lasersteer.vision.track import SpotTracker

    config = DetectorConfig(spot_colour=colour)
    out = {v: {"counts": [0, 0, 0], "false": 0, "errors": []} for v in ("memory", "colour only")}
    for seed in seeds:
        cfg = SimConfig(seed=seed, n_regions=3 + seed % 3, look=None if look == "none" else look)
        scene, camera = sim_scene(cfg, make_drive(None, cfg.plant, cfg.plant.size_wh))
        rng = np.random.default_rng(seed + 4099)
        h, w = scene.labels.shape
        ys, xs = np.nonzero(scene.fov & ~scene.glints & (scene.labels > 0))
        i = rng.integers(len(xs))
        goal = np.array([xs[i], ys[i]], float) + rng.uniform(-0.5, 0.5, 2)
        for _ in range(100):  # a start on lit tissue, off every residue and glint
            ang, r = rng.uniform(0, 2 * np.pi), rng.uniform(20, 60)
            start = goal + r * np.array([np.cos(ang), np.sin(ang)])
            sx, sy = int(round(start[0])), int(round(start[1]))
            if 8 <= sx < w - 8 and 8 <= sy < h - 8 and scene.fov[sy, sx] and scene.labels[sy, sx] == 0 \
                    and not scene.glints[sy - 8:sy + 9, sx - 8:sx + 9].any():
                break
        path = [(start, "aim")]
        xy, step = start.copy(), rng.uniform(2, 6)
        while np.hypot(*(xy - goal)) > 1e-9:
            xy = _step_towards(xy, goal, step)
            path.append((xy.copy(), "aim"))
        heading, speed = rng.uniform(0, 2 * np.pi), rng.uniform(0.5, 1.5)
        for _ in range(12):
            heading += rng.normal(0, 0.3)
            xy = np.clip(xy + speed * np.array([np.cos(heading), np.sin(heading)]), 0, [w - 1, h - 1])
            path.append((xy.copy(), "surgical"))
        path += [(None, "off")] * 4
        trackers = {"memory": SpotTracker(cfg.spot_diameter_px, config),
                    "colour only": SpotTracker(cfg.spot_diameter_px, config, remember_tissue=False)}
        for xy, laser in path:
            frame = scene.render(xy, laser=laser, rng=rng)
            image = camera(frame.image, frame.fov)
            for name, tr in trackers.items():
                m = tr.update(image)
                o = out[name]
                if laser == "off":
                    o["false"] += m is not None
                elif laser == "surgical":
                    e = None if m is None else float(np.hypot(*(np.asarray(m.xy) - xy)))
                    o["counts"][0 if e is not None and e <= 1.5 else 1 if e is None else 2] += 1
                    if e is not None and e <= 1.5:
                        o["errors"].append(e)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="1000-1039")
    ap.add_argument("--looks", default=None, help="comma-separated; default: none and every look")
    ap.add_argument("--colour", default="auto", choices=("auto", "green", "red", "blue"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--tracked", action="store_true", help="also follow the spot with a tracker (see above)")
    args = ap.parse_args()
    from lasersteer.sim.randomize import LOOKS

    looks = args.looks.split(",") if args.looks else ["none", *LOOKS]
    seeds = _parse_seeds(args.seeds)
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        results = list(pool.map(run_look, looks, [seeds] * len(looks), [args.colour] * len(looks)))
    print(f"# The spot under other looks -- {machine()}, git {git_rev()}, seeds {args.seeds}, "
          f"spot_colour {args.colour}\n")
    print("found / missed / wrong (a spot more than 1.5 px off) of", len(seeds), "spots each; false: a spot "
          "claimed in one of", len(seeds), "frames with none\n")
    rows = []
    for look, r in zip(looks, results):
        e = np.asarray(r["errors"])
        rms = f"{np.sqrt(np.mean(e ** 2)):.3f}" if len(e) else "-"
        rows.append([look, *("/".join(map(str, r["counts"][k])) for k in KEYS), r["false"][0], r["false"][1], rms])
    print(table(["look", *KEYS, "false, whole frame", "false, near", "RMS error of found spots, px"], rows))
    if not args.tracked:
        return
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        tracked = list(pool.map(run_tracked, looks, [seeds] * len(looks), [args.colour] * len(looks)))
    print(f"\n## Tracked ({len(seeds) * 12} surgical frames, {len(seeds) * 4} spotless frames a look)\n")
    rows = []
    for look, r in zip(looks, tracked):
        row = [look]
        for name in ("memory", "colour only"):
            o = r[name]
            e = np.asarray(o["errors"])
            row += ["/".join(map(str, o["counts"])), o["false"], f"{np.sqrt(np.mean(e ** 2)):.3f}" if len(e) else "-"]
        rows.append(row)
    print(table(["look", "with memory: found/missed/wrong", "false", "RMS px",
                 "colour only: found/missed/wrong", "false", "RMS px"], rows))


if __name__ == "__main__":
    main()
