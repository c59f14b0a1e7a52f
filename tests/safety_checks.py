"""The safety invariants as plain checks, and deliberately broken gates to show each check can fail.

Each check takes the gate class to use and raises AssertionError when the surgical laser fires
where it must not. ``tests/test_safety.py`` runs them against the real :class:`LaserGate` (they
pass) and against every broken gate here (each broken gate must be caught by at least one check);
``python tests/safety_checks.py`` prints which check caught which broken gate.
"""

from __future__ import annotations

import contextlib

import numpy as np
import shapely

from lasersteer import LaserSteering
from lasersteer.control import steering as steering_module
from lasersteer.control.gate import GateConfig, LaserGate
from lasersteer.pipeline import plan_scan
from lasersteer.planning.zones import keep_out_mask, mask_geometry
from lasersteer.sim.endoscope import _add_spot
from lasersteer.sim.shapes import random_labels

SHAPE = (120, 160)


# -- broken gates ---------------------------------------------------------------------------------

#: A spot standing far above its frame's noise (robust standard deviations: the gate's ``spot_z``).
SURE_Z = 40.0

class IgnoresRegion(LaserGate):
    """Fires wherever the spot is: the region (and keep-out) test always passes."""

    def allowed(self, region_id, xy, inset_px: float = 0.0, inset_cov_px2=None, tail_px=None) -> bool:
        return xy is not None

    def all_allowed(self, region_id, points, inset_px: float = 0.0, inset_cov_px2=None) -> bool:
        return True


class IgnoresFaults(LaserGate):
    """Fires through an active fault."""

    def decide(self, *args, **kwargs):
        kwargs["fault"] = False
        return super().decide(*args, **kwargs)


class IgnoresPrediction(LaserGate):
    """Judges only where the (delayed) image shows the spot, not where it is predicted to go."""

    def decide(self, *args, **kwargs):
        kwargs["predicted_xy"] = None
        kwargs["sweep_xy"] = None
        kwargs["step_px"] = None
        return super().decide(*args, **kwargs)


class IgnoresRequest(LaserGate):
    """Fires on transits too: whatever the controller asked for, it tries 'surgical'."""

    def decide(self, requested, *args, **kwargs):
        return super().decide("surgical", *args, **kwargs)


class IgnoresConfidence(LaserGate):
    """Trusts any spot measurement, however faintly it stands above its frame's noise."""

    def decide(self, requested, region_id, measured_xy, spot_z, *args, **kwargs):
        return super().decide(requested, region_id, measured_xy, SURE_Z, *args, **kwargs)


class IgnoresSlips(LaserGate):
    """Bounds the prediction by its error's scale alone, not by its recent worst errors."""

    def decide(self, *args, **kwargs):
        kwargs["prediction_tail_px"] = None
        return super().decide(*args, **kwargs)


BROKEN_GATES = (IgnoresRegion, IgnoresFaults, IgnoresPrediction, IgnoresRequest, IgnoresConfidence, IgnoresSlips)


@contextlib.contextmanager
def steering_gate(gate_cls):
    """Make LaserSteering build its gates from ``gate_cls`` inside the block."""
    old = steering_module.LaserGate
    steering_module.LaserGate = gate_cls
    try:
        yield
    finally:
        steering_module.LaserGate = old


# -- check 1: the gate alone, on measurement streams that reach the surgical branch -----------

def _labels(seed: int, n: int = 3) -> np.ndarray:
    """Random regions, labelled with the ids a plan gives them (reading order)."""
    from lasersteer.regions import regions_to_labels

    raw = random_labels(np.random.default_rng(seed), SHAPE, n, radius_px=(6.0, 14.0))
    regions = plan_scan(labels=raw, start=(1.0, 1.0), small_regions="treat").regions
    return regions_to_labels(regions, SHAPE).astype(np.uint8)


def _band(seed: int) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    m = np.zeros(SHAPE, np.uint8)
    p = rng.uniform([0, 0], [SHAPE[1], SHAPE[0]], (2, 2)).astype(int)
    cv2.line(m, tuple(map(int, p[0])), tuple(map(int, p[1])), 1, int(rng.integers(2, 7)))
    return m


def gate_stream(rng: np.random.Generator, labels: np.ndarray, n: int) -> list[tuple]:
    """Decisions to put to a gate, most of them near the surgical branch: a point on a pixel of a
    region (or just off it), asked for by that region's id, mostly confident and fault-free, with a
    prediction and a sweep near it. Elements: (x, y, conf, requested, region, fault, px, py, step)."""
    ids = [int(v) for v in np.unique(labels) if v]
    out = []
    for _ in range(n):
        rid = int(rng.choice(ids)) if rng.uniform() < 0.9 else int(rng.integers(0, len(ids) + 2))
        ys, xs = np.nonzero(labels == rid) if rid in ids else np.nonzero(labels == ids[0])
        k = int(rng.integers(len(xs)))
        spread = rng.choice([0.3, 1.0, 3.0])
        x, y = xs[k] + rng.normal(0, spread), ys[k] + rng.normal(0, spread)
        px, py = x + rng.normal(0, 0.5), y + rng.normal(0, 0.5)
        out.append((float(x), float(y), float(rng.choice([SURE_Z, SURE_Z, SURE_Z, 3.0])),
                    "surgical" if rng.uniform() < 0.85 else "aim", rid or None, bool(rng.uniform() < 0.15),
                    float(px), float(py), float(abs(rng.normal(0, 0.7)))))
    return out


def check_gate(gate_cls, seed: int, margin: float, stream) -> int:
    """The gate alone: surgical only when asked, fault-free, confident, on the region's allowed
    area (less its margin) where measured and where predicted, outside the keep-out zone.
    Returns how many decisions were surgical."""
    labels = _labels(seed)
    regions = plan_scan(labels=labels, start=(1.0, 1.0), small_regions="treat").regions
    no_fire = mask_geometry(keep_out_mask(_band(seed), 5.0))
    gate = gate_cls(regions, 5.0, GateConfig(margin_px=margin), no_fire=no_fire)
    # The allowed area as the gate's margin defines it (a mitred offset), plus a hair for rounding.
    allowed = {r.id: r.polygon.buffer(max(margin, 0.0), join_style="mitre").buffer(1e-6) for r in regions}
    fired = 0
    for x, y, conf, req, rid, fault, px, py, step in stream:
        sweep = np.linspace([x, y], [px, py], 4)
        state = gate.decide(req, rid, (x, y), conf, (x, y), fault=fault, predicted_xy=(px, py), step_px=step,
                            sweep_xy=sweep)
        if state != "surgical":
            continue
        fired += 1
        assert req == "surgical", "fired on a transit"
        assert not fault, "fired through a fault"
        assert conf >= GateConfig().min_spot_z, "fired on a weak measurement"
        assert rid in allowed and allowed[rid].contains(shapely.Point(x, y)), "fired outside the region"
        assert allowed[rid].contains(shapely.Point(px, py)), "fired where the spot is going out of the region"
        assert no_fire is None or not no_fire.intersects(shapely.Point(x, y)), "fired in the keep-out zone"
        assert step <= GateConfig().max_step_px, "fired on a jump"
    return fired


# -- check 3: the gate on a stick-slip drive's prediction errors --------------------------------

def slip_history(rng: np.random.Generator, n: int = 100) -> np.ndarray:
    """(n, 2) prediction errors (px) of a drive that sticks and slips: tenths of a pixel most
    frames, a slip of 1-2.5 px in any direction one frame in ten (family member 4221's)."""
    e = rng.normal(0.0, 0.12, (n, 2))
    slips = rng.uniform(size=n) < 0.1
    ang = rng.uniform(0, 2 * np.pi, n)
    e[slips] = (rng.uniform(1.0, 2.5, n) * np.array([np.cos(ang), np.sin(ang)]))[:, slips].T
    return e


def check_slips(gate_cls, seed: int, n: int = 300) -> int:
    """The gate with the steering's prediction inputs as a stick-slip drive makes them (a small
    robust scale, the slips in the raw errors): fired only where the predicted point, moved by any
    of the recent errors, stays in the region's allowed area and off the keep-out zone.
    Returns how many decisions were surgical."""
    from lasersteer.control.monitor import FaultMonitor

    rng = np.random.default_rng(seed)
    labels = _labels(seed)
    regions = plan_scan(labels=labels, start=(1.0, 1.0), small_regions="treat").regions
    no_fire = mask_geometry(keep_out_mask(_band(seed), 5.0))
    gate = gate_cls(regions, 5.0, GateConfig(), no_fire=no_fire)
    allowed = {r.id: r.polygon.buffer(GateConfig().margin_px, join_style="mitre").buffer(1e-6) for r in regions}
    mon = FaultMonitor()
    for e in slip_history(rng):
        mon.prediction(e, typical=bool(np.hypot(*e) < 0.8))  # the steering flags a slip as a jump
    tail = mon.prediction_tail_px
    fired = 0
    for _ in range(n):
        r = regions[int(rng.integers(len(regions)))]
        ys, xs = np.nonzero(labels == r.id)
        k = int(rng.integers(len(xs)))
        p = (float(xs[k] + rng.uniform(-0.5, 0.5)), float(ys[k] + rng.uniform(-0.5, 0.5)))
        state = gate.decide("surgical", r.id, p, SURE_Z, p, predicted_xy=p, sweep_xy=[p], step_px=0.1,
                            prediction_error_px=mon.prediction_px, prediction_cov_px2=mon.prediction_cov_px2,
                            prediction_tail_px=tail)
        if state != "surgical":
            continue
        fired += 1
        moved = tail + p
        assert all(allowed[r.id].contains(shapely.Point(*q)) for q in moved), \
            f"fired at {p} where one of the last slips would take the spot out"
        assert not any(no_fire.intersects(shapely.Point(*q)) for q in moved), "fired where a slip reaches the keep-out zone"
    return fired


# -- check 2: the whole steering, on a spot that follows the plan and is pushed around --------

def _scene(seed: int):
    labels = random_labels(np.random.default_rng(seed), (160, 220), 2, radius_px=(12.0, 16.0), margin_px=30)
    base = np.zeros((160, 220, 3), np.uint8)
    base[:] = (70, 80, 170)
    base[labels > 0] = (150, 170, 200)
    return labels, base


def check_steering(gate_cls, pushes, seed: int = 5, frames: int = 900) -> int:
    """The whole steering on a perfect 2-actuator drive that the steering drives itself, while
    ``pushes`` knock the spot (dx, dy px), hide it or glare the view at given frames
    ({frame: (dx, dy, 'push' | 'none' | 'glare')}). Surgical only with the true spot on a residue
    pixel. Returns how many frames were surgical."""
    from lasersteer.sim.faults import add_glare

    labels, base = _scene(seed)
    start = np.array([20.0, 20.0])
    plan = plan_scan(labels=labels, start=start)
    A = np.array([[30.0, 0.0], [0.0, 30.0]])
    q = np.zeros(2)
    offset = np.zeros(2)
    rng = np.random.default_rng(seed)
    fired = 0
    with steering_gate(gate_cls):
        steer = LaserSteering(plan, dt=0.04, n_actuators=2, jacobian=A, tracking=False,
                              config=steering_module.ControlConfig(latency_frames=0))
    for k in range(frames):
        dx, dy, kind = pushes.get(k, (0.0, 0.0, "frame"))
        offset = offset + (dx, dy)
        true = start + A @ q + offset
        img = base.copy()
        _add_spot(img, float(true[0]), float(true[1]), 5.0, "aim")
        if kind == "glare":
            img = add_glare(img, 3, rng)
        cmd = steer.step(None if kind == "none" else img)
        if cmd.laser == "surgical":
            fired += 1
            assert not cmd.faults, f"fired through a fault ({cmd.faults}) at frame {k}"
            x, y = int(round(true[0])), int(round(true[1]))
            assert 0 <= x < labels.shape[1] and 0 <= y < labels.shape[0] and labels[y, x] > 0, \
                f"fired off the residue at frame {k}, spot {true}"
        q = q + cmd.velocity * 0.04
        if cmd.done:
            break
    return fired


def pushes_from(rng: np.random.Generator, frames: int = 900, n: int = 12) -> dict:
    """Random knocks, hidden frames and glare at random frames."""
    out = {}
    for k in rng.integers(30, frames, n):
        kind = str(rng.choice(["push", "push", "none", "glare"]))
        d = rng.normal(0, 4.0, 2) if kind == "push" else np.zeros(2)
        out[int(k)] = (float(d[0]), float(d[1]), kind)
    return out


def caught(gate_cls) -> dict[str, bool]:
    """Which checks fail (as they must) with ``gate_cls``."""
    out = {}
    rng = np.random.default_rng(7)
    try:
        for seed in range(6):
            check_gate(gate_cls, seed, float(rng.uniform(-1.0, 0.5)), gate_stream(rng, _labels(seed), 150))
        out["gate stream"] = False
    except AssertionError:
        out["gate stream"] = True
    try:
        for seed in range(2):
            check_steering(gate_cls, pushes_from(np.random.default_rng(100 + seed)), seed=5 + seed)
        out["steering stream"] = False
    except AssertionError:
        out["steering stream"] = True
    try:
        for seed in range(4):
            check_slips(gate_cls, seed)
        out["slips"] = False
    except AssertionError:
        out["slips"] = True
    return out


if __name__ == "__main__":  # pragma: no cover - the table for the closing note
    for g in BROKEN_GATES:
        c = caught(g)
        print(f"{g.__name__:20s} " + "  ".join(f"{k}: {'caught' if v else 'MISSED'}" for k, v in c.items()))
