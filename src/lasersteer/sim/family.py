"""A family of drives for development: robots the controller was not tuned on.

A lab's drive is unknown to lasersteer but for the velocity limit it declares.
:func:`sample_drive` draws one member of a family that spans what such drives do
(issue 11): 2 to 9 actuators; columns of the image Jacobian in any direction,
mirrored or not, with gains spread over 20x and cross-coupling; a first-order
lag of 0-120 ms; stiction; backlash of up to 3 px at the spot; a smooth
nonlinearity (the Jacobian varies by up to 30 % across the view); 1-3 frames of
latency; sensor and actuation noise. The simulated Panda + flexible tool is a
member too (:class:`PandaDrive`).

Every drive offers the same interface to the closed loop (:class:`Drive`): the
true spot, an actuator step, the model Jacobian a calibrated user would have,
and the hooks the fault scenarios use (a knock that displaces the spot, a
stalled actuator).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

__all__ = ["DriveConfig", "Drive", "LinearDrive", "PandaDrive", "sample_drive", "make_drive", "FAMILY_TUNE_SEEDS",
           "FAMILY_REPORT_SEEDS"]

#: Family seeds the controller's settings were chosen on; the report seeds were never looked at.
FAMILY_TUNE_SEEDS = range(0, 40)
#: The current report set (never tuned on). Earlier report sets became development sets once a
#: member of theirs was looked into: 1000-1199, 2000-2199, 4000-4199, 4200-4399 (benchmarks/RESULTS.md).
FAMILY_REPORT_SEEDS = range(4400, 4600)


@dataclass(frozen=True)
class DriveConfig:
    """One drive of the family (units: px at the spot, each actuator's own units, seconds).

    kind: 'linear' (a generic drive, the fields below) or 'panda' (the simulated Panda + tool,
        :class:`lasersteer.sim.plant.PlantConfig`; the fields below are then unused).
    columns_px: (2, n) image Jacobian at the view's centre, px per actuator unit.
    lag_s: first-order lag of each actuator's velocity, seconds.
    stiction: rate lost to Coulomb friction per actuator (units/s): commands below it do not move.
    backlash: play of each actuator (units, full width) before its output follows a reversal.
    warp: smooth nonlinearity of the spot's map: the Jacobian scales by up to ``1 + 3 warp``
        towards the view's edge (radial), plus ``warp`` of shear.
    latency_frames: the image shows the spot as it was this many frames ago.
    noise_sigma: camera sensor noise, grey levels.
    rate_noise: actuation noise, share of the commanded rate (1-sigma, per frame).
    max_rate: declared velocity limit of each actuator (units/s); commands beyond it saturate.
    limits: (n, 2) actuator position limits (units) around the start, or None (no limit).
    start_offset_px: where the spot starts, from the view's centre.
    """

    kind: str = "linear"
    columns_px: tuple = ((40.0, 0.0), (0.0, 40.0))
    lag_s: float = 0.0
    stiction: tuple = (0.0, 0.0)
    backlash: tuple = (0.0, 0.0)
    warp: float = 0.0
    latency_frames: int = 1
    noise_sigma: float = 2.0
    rate_noise: float = 0.0
    max_rate: tuple = (4.0, 4.0)
    limits: tuple | None = None
    start_offset_px: tuple = (0.0, 0.0)
    seed: int = 0

    @property
    def n_actuators(self) -> int:
        return 9 if self.kind == "panda" else int(np.asarray(self.columns_px).shape[1])

    def describe(self) -> str:
        """One line: what this member is."""
        if self.kind == "panda":
            return "Panda + 2-DoF wire-driven tool (9 actuators)"
        J = np.asarray(self.columns_px, float)
        g = np.hypot(*J)
        mirror = np.linalg.det(J[:, :2]) < 0 if J.shape[1] >= 2 else False
        return (f"{J.shape[1]} actuators, gains {g.min():.0f}-{g.max():.0f} px/unit, lag {1000 * self.lag_s:.0f} ms, "
                f"latency {self.latency_frames} frames, backlash up to {max(np.asarray(self.backlash) * g):.1f} px, "
                f"warp {self.warp:.2f}{', mirrored' if mirror else ''}")


def sample_drive(seed: int | np.random.Generator, panda_share: float = 0.0) -> DriveConfig:
    """Draw one member of the family (seeded). ``panda_share``: chance that it is the Panda + tool."""
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    s = int(seed) if not isinstance(seed, np.random.Generator) else 0
    if rng.uniform() < panda_share:
        return DriveConfig(kind="panda", latency_frames=int(rng.integers(1, 4)), seed=s)
    n = int(rng.choice([2, 2, 2, 3, 3, 4, 5, 6, 7, 8, 9]))
    # Gains spread over 20x (5-100 px per unit), log-uniform; directions anywhere; some mirrored.
    gains = np.exp(rng.uniform(np.log(5.0), np.log(100.0), n))
    base = rng.uniform(0, 2 * np.pi)
    ang = base + np.arange(n) * (np.pi / 2 if n == 2 else np.pi / n) + rng.normal(0, 0.25, n)
    if rng.uniform() < 0.5:
        ang[1::2] += np.pi  # alternate signs: a mirrored drive for n = 2
    cols = np.vstack([np.cos(ang), np.sin(ang)]) * gains
    # Cross-coupling: each column leaks into the others' directions.
    coupling = rng.uniform(0, 0.3)
    mix = np.eye(n) + coupling * rng.normal(0, 1, (n, n)) / np.sqrt(n)
    np.fill_diagonal(mix, 1.0)
    cols = cols @ mix
    if np.linalg.matrix_rank(cols) < 2 or np.linalg.svd(cols, compute_uv=False)[-1] < 0.15 * np.hypot(*cols).max():
        cols[:, 1] = np.array([-cols[1, 0], cols[0, 0]]) * (np.hypot(*cols[:, 1]) / max(np.hypot(*cols[:, 0]), 1e-9))
    g = np.hypot(*cols)
    # The declared limit lets each actuator move the spot at 60-300 px/s.
    max_rate = rng.uniform(60.0, 300.0, n) / g
    backlash = np.where(rng.uniform(size=n) < 0.6, rng.uniform(0.0, 3.0, n), 0.0) / g
    stiction = np.where(rng.uniform(size=n) < 0.6, rng.uniform(0.0, 0.04, n), 0.0) * max_rate
    return DriveConfig(
        kind="linear", columns_px=tuple(map(tuple, cols.tolist())), lag_s=float(rng.uniform(0.0, 0.12)),
        stiction=tuple(stiction.tolist()), backlash=tuple(backlash.tolist()), warp=float(rng.uniform(0.0, 0.1)),
        latency_frames=int(rng.integers(1, 4)), noise_sigma=float(rng.uniform(1.0, 4.0)),
        rate_noise=float(rng.uniform(0.0, 0.03)), max_rate=tuple(max_rate.tolist()),
        start_offset_px=tuple(rng.uniform(-80, 80, 2).tolist()), seed=s)


class Drive:
    """What the closed loop needs of a simulated drive (see the module docstring)."""

    n_actuators: int
    max_rate: np.ndarray
    weights: np.ndarray
    latency_frames: int

    def spot_px(self) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def apply(self, rate_cmd: np.ndarray, dt_s: float) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def model_jacobian(self) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def secondary(self) -> np.ndarray | None:
        """A null-space task for redundant drives (None: none)."""
        return None

    def calibration(self) -> tuple[tuple, tuple]:
        """(backlash, stiction) per actuator as a calibrated user knows them."""
        return (0.0,) * self.n_actuators, (0.0,) * self.n_actuators

    def displace(self, delta_px) -> None:  # pragma: no cover - interface
        """A knock or a slipping wire: the spot jumps by ``delta_px`` and the motors do not move."""
        raise NotImplementedError

    def set_stalled(self, stalled: bool) -> None:  # pragma: no cover - interface
        """Stall (or release) the actuator that moves the spot most."""
        raise NotImplementedError


class LinearDrive(Drive):
    """A generic drive from :class:`DriveConfig` (kind 'linear')."""

    def __init__(self, config: DriveConfig, size_wh=(768, 576), rng: np.random.Generator | None = None):
        self.config = config
        self.A = np.asarray(config.columns_px, float).reshape(2, -1)
        self.n_actuators = self.A.shape[1]
        self.max_rate = np.asarray(config.max_rate, float)
        self.weights = np.ones(self.n_actuators)
        self.latency_frames = int(config.latency_frames)
        w, h = size_wh
        self._centre = np.array([w / 2.0, h / 2.0])
        self._radius = 0.5 * float(np.hypot(w, h))
        self.s0 = self._centre + np.asarray(config.start_offset_px, float)
        self.motor = np.zeros(self.n_actuators)
        self.q = np.zeros(self.n_actuators)  # output positions (after the play)
        self.rate = np.zeros(self.n_actuators)  # lagged actual rate
        self.offset_px = np.zeros(2)
        self._stalled = np.zeros(self.n_actuators, bool)
        self._rng = rng if rng is not None else np.random.default_rng(config.seed + 17)
        lim = None if config.limits is None else np.asarray(config.limits, float).reshape(-1, 2)
        self._limits = lim

    def _warp(self, p: np.ndarray) -> np.ndarray:
        k = self.config.warp
        if not k:
            return p
        d = (p - self._centre) / self._radius
        r2 = float(d @ d)
        return self._centre + self._radius * (d * (1 + k * r2) + k * np.array([d[1] * d[1], d[0] * d[1]]))

    def _warp_jacobian(self, p: np.ndarray) -> np.ndarray:
        k = self.config.warp
        if not k:
            return np.eye(2)
        d = (p - self._centre) / self._radius
        r2 = float(d @ d)
        return (1 + k * r2) * np.eye(2) + 2 * k * np.outer(d, d) + k * np.array([[0.0, 2 * d[1]], [d[1], d[0]]])

    def spot_px(self) -> np.ndarray:
        return self._warp(self.s0 + self.A @ self.q) + self.offset_px

    def model_jacobian(self) -> np.ndarray:
        return self._warp_jacobian(self.s0 + self.A @ self.q) @ self.A

    def calibration(self):
        return tuple(self.config.backlash), tuple(self.config.stiction)

    def apply(self, rate_cmd: np.ndarray, dt_s: float, substeps: int = 4) -> None:
        cfg = self.config
        cmd = np.clip(np.asarray(rate_cmd, float), -self.max_rate, self.max_rate)
        if cfg.rate_noise:
            cmd = cmd * (1 + cfg.rate_noise * self._rng.normal(size=self.n_actuators))
        h = dt_s / substeps
        a = 1.0 if cfg.lag_s <= 0 else 1.0 - np.exp(-h / cfg.lag_s)
        f = np.asarray(cfg.stiction, float)
        half = np.asarray(cfg.backlash, float) / 2
        for _ in range(substeps):
            self.rate = self.rate + a * (cmd - self.rate)
            r = np.sign(self.rate) * np.maximum(np.abs(self.rate) - f, 0.0)
            r = np.where(self._stalled, 0.0, r)
            self.motor = self.motor + r * h
            if self._limits is not None:
                self.motor = np.clip(self.motor, self._limits[:, 0] - half, self._limits[:, 1] + half)
            q = np.where(self.motor - self.q > half, self.motor - half, self.q)
            self.q = np.where(self.motor - q < -half, self.motor + half, q)
            if self._limits is not None:
                self.q = np.clip(self.q, self._limits[:, 0], self._limits[:, 1])

    def displace(self, delta_px) -> None:
        self.offset_px = self.offset_px + np.asarray(delta_px, float)

    def set_stalled(self, stalled: bool) -> None:
        self._stalled[:] = False
        if stalled:
            self._stalled[int(np.argmax(np.hypot(*self.A)))] = True


class PandaDrive(Drive):
    """The simulated Panda arm + 2-DoF wire-driven tool (:class:`lasersteer.sim.plant.Plant`) as a drive.

    Arm joints cost ``arm_weight`` in the weighted pseudo-inverse and are held near their rest
    by a null-space task; the tool's bending wires do the fine work.
    """

    def __init__(self, plant_config=None, arm_weight: float = 200.0, arm_hold_gain: float = 1.0):
        from .plant import Plant, PlantConfig

        self.plant = Plant(plant_config or PlantConfig())
        self.n_actuators = 9
        self.max_rate = np.full(9, 1.0)
        self.weights = np.r_[np.full(7, arm_weight), 1.0, 1.0]
        self.latency_frames = self.plant.config.latency_frames
        self._q_rest = self.plant.q[:7].copy()
        self._hold = float(arm_hold_gain)
        self._jac: tuple[int, np.ndarray] | None = None
        self._steps = 0
        self._knock: tuple[np.ndarray, np.ndarray] | None = None

    def spot_px(self) -> np.ndarray:
        return self.plant.spot_px()

    def apply(self, rate_cmd, dt_s: float) -> None:
        self.plant.apply(np.clip(np.asarray(rate_cmd, float), -self.max_rate, self.max_rate), dt_s)
        self._steps += 1

    def model_jacobian(self) -> np.ndarray:
        # The model Jacobian changes slowly along the path: refresh it every few frames.
        k = self._steps // 4
        if self._jac is None or self._jac[0] != k:
            self._jac = (k, self.plant.image_jacobian(np.concatenate([self.plant.q[:7], self.plant.motor])))
        return self._jac[1]

    def secondary(self) -> np.ndarray:
        v = np.zeros(9)
        v[:7] = -self._hold * (self.plant.q[:7] - self._q_rest)
        return v

    def calibration(self):
        pc = self.plant.config
        return (0.0,) * 7 + (pc.backlash_rad,) * 2, (0.0,) * 7 + (pc.stiction_rad_s,) * 2

    def displace(self, delta_px) -> None:
        # A knock bends the tool: the bending angles that move the spot by delta (locally); the
        # same knock the other way undoes exactly what this one did.
        delta = np.asarray(delta_px, float)
        if self._knock is not None and np.allclose(delta, -self._knock[0]):
            self.plant.slip_wire(-self._knock[1])
            self._knock = None
            return
        J = self.plant.image_jacobian()[:, 7:9]
        du = np.linalg.lstsq(J, delta, rcond=None)[0]
        self.plant.slip_wire(du)
        self._knock = (delta, du)

    def set_stalled(self, stalled: bool) -> None:
        self.plant.stalled[:] = False
        self.plant.stalled[0] = bool(stalled)


def make_drive(config: DriveConfig | None, plant_config=None, size_wh=(768, 576), **panda_kw) -> Drive:
    """The simulated drive for ``config`` (None or kind 'panda': the Panda + tool)."""
    if config is None or config.kind == "panda":
        from .plant import PlantConfig

        pc = plant_config or PlantConfig()
        if config is not None:
            pc = replace(pc, latency_frames=config.latency_frames)
        return PandaDrive(pc, **panda_kw)
    return LinearDrive(config, size_wh)
