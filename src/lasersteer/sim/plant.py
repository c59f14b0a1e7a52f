"""The simulated platform: a Franka Panda carrying a 2-DoF wire-driven flexible tool, a fixed endoscope.

Eye-to-hand (paper §III-IV): the camera is fixed and looks at the cavity
surface; the laser leaves the tip of the flexible tool, which the Panda
carries. Joint vector ``q`` (9): the Panda's 7 joints (rad, kinematics from
roboticstoolbox-python's Panda model) and the tool's two bending angles
``u = theta (cos phi, sin phi)`` (rad) of a constant-curvature section.

The spot is where the tip's ray meets the tissue surface: a plane, or a gently
curved bowl (``surface_curvature_per_mm``). The camera is a pinhole above the
surface looking straight down, at ``mm_per_px`` on the plane through the
start point, with a rotation about its optical axis and an optional mirror, so
that a controller that is not told the mapping must identify it.

Actuation faults (§IV-B: small motions of the distal part are limited by the
friction of wires driven from 1 m away): each bending wire has backlash (lost
motion on reversal) and stiction (commanded rates below a threshold do not
move it; above it, the threshold is lost to friction). The arm tracks its
velocity commands. Parameters live in :class:`PlantConfig`.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import NotAvailableError

__all__ = ["PlantConfig", "Plant"]


@dataclass(frozen=True)
class PlantConfig:
    """Platform and fault parameters (lengths in mm, angles in rad, times in s).

    Attributes:
        size_wh: camera image size, pixels (the paper's 768 x 576).
        mm_per_px: scale on the tissue (the paper's 0.12 mm/px).
        frame_rate_hz: camera rate (25 frames/s).
        shaft_mm: rigid shaft from the Panda's flange to the bending section.
        bend_length_mm: length of the constant-curvature section.
        standoff_mm: tip-to-tissue distance along the straight tool.
        bend_limit_rad: |u| limit of each bending angle.
        camera_yaw_rad, camera_mirror: image rotation about the optical axis, mirror.
        surface_curvature_per_mm: curvature of the tissue bowl (0: a plane; 1/200 is gentle).
        camera_height_mm: the pinhole's height above the start point.
        backlash_rad: lost motion of each wire on reversal (full play).
        stiction_rad_s: wire rate lost to friction (Coulomb on rate).
        latency_frames: the image shows the spot as it was this many frames ago.
        noise_sigma: sensor noise, grey levels.
        substeps: integration steps per frame.
    """

    size_wh: tuple[int, int] = (768, 576)
    mm_per_px: float = 0.12
    frame_rate_hz: float = 25.0
    shaft_mm: float = 120.0
    bend_length_mm: float = 30.0
    standoff_mm: float = 60.0
    bend_limit_rad: float = 1.0
    camera_yaw_rad: float = 0.0
    camera_mirror: bool = False
    backlash_rad: float = 0.004
    stiction_rad_s: float = 0.004
    latency_frames: int = 1
    noise_sigma: float = 2.0
    substeps: int = 4
    surface_curvature_per_mm: float = 0.0
    camera_height_mm: float = 150.0

    @property
    def dt_s(self) -> float:
        return 1.0 / self.frame_rate_hz

    def ideal(self) -> "PlantConfig":
        """The same platform without actuation faults or latency."""
        return replace(self, backlash_rad=0.0, stiction_rad_s=0.0, latency_frames=0)


def _panda():
    try:
        import roboticstoolbox as rtb
    except ImportError as exc:  # pragma: no cover - a declared dependency
        raise NotAvailableError("the simulated Panda needs roboticstoolbox-python: pip install "
                                "roboticstoolbox-python") from exc
    return rtb.models.Panda()


def _tool_tip(u: np.ndarray, length_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Tip position (mm) and unit tangent of a constant-curvature section, in its base frame (z along it)."""
    theta = float(np.hypot(u[0], u[1]))
    if theta < 1e-9:
        return np.array([0.0, 0.0, length_mm]), np.array([0.0, 0.0, 1.0])
    c, s = u[0] / theta, u[1] / theta
    r = length_mm / theta
    p = np.array([r * (1 - np.cos(theta)) * c, r * (1 - np.cos(theta)) * s, r * np.sin(theta)])
    t = np.array([np.sin(theta) * c, np.sin(theta) * s, np.cos(theta)])
    return p, t


@dataclass
class Plant:
    """State and kinematics of the simulated platform. ``q`` is the true joint vector (9,)."""

    config: PlantConfig = field(default_factory=PlantConfig)
    q0_arm: np.ndarray | None = None

    def __post_init__(self):
        self.robot = _panda()
        arm = np.array(self.robot.qr if self.q0_arm is None else self.q0_arm, float)
        self.q = np.concatenate([arm, [0.0, 0.0]])
        self.motor = np.zeros(2)  # wire motor positions, in bending-angle units
        # Faults the simulator can inject: a wire slipping on its pulley shifts the motor-to-tip
        # relation; a stalled motor ignores its command.
        self.slip = np.zeros(2)
        self.stalled = np.zeros(2, bool)
        T = self._flange(self.q)
        tip, direction = self._tip_ray(self.q, T)
        self.plane_z_mm = float(tip[2] + direction[2] * self.config.standoff_mm)
        p0 = self._hit(tip, direction)
        self._origin_mm = p0[:2].copy()
        yaw = self.config.camera_yaw_rad
        rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
        mirror = np.diag([1.0, -1.0]) if self.config.camera_mirror else np.eye(2)
        self._cam = rot @ mirror / self.config.mm_per_px
        w, h = self.config.size_wh
        self._centre_px = np.array([w / 2.0, h / 2.0])
        self.qlim = np.vstack([np.column_stack(self.robot.qlim),
                               [[-self.config.bend_limit_rad, self.config.bend_limit_rad]] * 2])

    # -- kinematics ------------------------------------------------------------------------
    def _flange(self, q: np.ndarray) -> np.ndarray:
        T = np.array(self.robot.fkine(q[:7]).A)
        T[:3, 3] *= 1000.0  # m -> mm
        return T

    def _tip_ray(self, q: np.ndarray, T: np.ndarray | None = None):
        """Tip position (mm, world) and the laser's unit direction."""
        T = self._flange(q) if T is None else T
        R, o = T[:3, :3], T[:3, 3]
        p_local, t_local = _tool_tip(q[7:9], self.config.bend_length_mm)
        p_local = p_local + np.array([0.0, 0.0, self.config.shaft_mm])
        return o + R @ p_local, R @ t_local

    def _surface_z(self, xy: np.ndarray) -> float:
        k = self.config.surface_curvature_per_mm
        if not k or not hasattr(self, "_origin_mm"):
            return self.plane_z_mm
        d = xy - self._origin_mm
        return self.plane_z_mm + 0.5 * k * float(d @ d)

    def _hit(self, tip: np.ndarray, direction: np.ndarray) -> np.ndarray:
        if direction[2] > -1e-6:
            return np.array([np.nan, np.nan, np.nan])
        lam = (self.plane_z_mm - tip[2]) / direction[2]
        if self.config.surface_curvature_per_mm and hasattr(self, "_origin_mm"):
            # Newton on g(lam) = z(lam) - surface(x(lam), y(lam)), from the plane's solution.
            k = self.config.surface_curvature_per_mm
            for _ in range(6):
                p = tip + lam * direction
                d = p[:2] - self._origin_mm
                g = p[2] - self._surface_z(p[:2])
                dg = direction[2] - k * float(d @ direction[:2])
                if abs(dg) < 1e-12:
                    break
                step = g / dg
                lam -= step
                if abs(step) < 1e-9:
                    break
        return tip + lam * direction

    def _project(self, p: np.ndarray) -> np.ndarray:
        depth = self.plane_z_mm + self.config.camera_height_mm - p[2]
        scale = self.config.camera_height_mm / depth
        return self._centre_px + self._cam @ ((p[:2] - self._origin_mm) * scale)

    def spot_px(self, q: np.ndarray | None = None) -> np.ndarray:
        """True spot position (x, y) in pixels for joint vector ``q`` (default: the current state)."""
        q = self.q if q is None else q
        return self._spot_from(self._flange(q), q[7:9])

    def _spot_from(self, T: np.ndarray, u: np.ndarray) -> np.ndarray:
        R, o = T[:3, :3], T[:3, 3]
        p_local, t_local = _tool_tip(u, self.config.bend_length_mm)
        p_local = p_local + np.array([0.0, 0.0, self.config.shaft_mm])
        return self._project(self._hit(o + R @ p_local, R @ t_local))

    def image_jacobian(self, q: np.ndarray | None = None, eps: float = 1e-5) -> np.ndarray:
        """d(spot_px)/dq, (2, 9): what a calibrated user's model gives.

        Arm columns chain the Panda's geometric Jacobian (roboticstoolbox ``jacob0``)
        with the spot's sensitivity to a flange twist; tool columns differentiate the
        tool model. One forward-kinematics call per evaluation.
        """
        q = self.q if q is None else np.asarray(q, float)
        T = self._flange(q)
        u = q[7:9]
        D = np.zeros((2, 6))  # spot per world-frame flange twist (v in mm, w in rad)
        for i in range(6):
            Tp, Tm = T.copy(), T.copy()
            if i < 3:
                Tp[i, 3] += eps
                Tm[i, 3] -= eps
            else:
                w = np.zeros(3)
                w[i - 3] = eps
                K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
                Tp[:3, :3] = (np.eye(3) + K) @ T[:3, :3]
                Tm[:3, :3] = (np.eye(3) - K) @ T[:3, :3]
                # Rotation about the flange origin: the origin itself does not move.
            D[:, i] = (self._spot_from(Tp, u) - self._spot_from(Tm, u)) / (2 * eps)
        J0 = np.array(self.robot.jacob0(q[:7]))
        J0[:3] *= 1000.0  # m/rad -> mm/rad
        J = np.zeros((2, 9))
        J[:, :7] = D @ J0
        for i in range(2):
            du = np.zeros(2)
            du[i] = eps
            J[:, 7 + i] = (self._spot_from(T, u + du) - self._spot_from(T, u - du)) / (2 * eps)
        return J

    # -- dynamics --------------------------------------------------------------------------
    def slip_wire(self, du_rad) -> None:
        """Let the wires slip by ``du_rad`` (2,): the bending section jumps, the motors do not."""
        du = np.asarray(du_rad, float)
        self.slip = self.slip + du
        self.q[7:9] = np.clip(self.q[7:9] + du, -self.config.bend_limit_rad, self.config.bend_limit_rad)

    def apply(self, qdot_cmd: np.ndarray, dt_s: float) -> None:
        """Integrate commanded joint rates (9,) for ``dt_s`` through the actuation faults."""
        cfg = self.config
        qdot_cmd = np.asarray(qdot_cmd, float)
        h = dt_s / cfg.substeps
        for _ in range(cfg.substeps):
            self.q[:7] = np.clip(self.q[:7] + qdot_cmd[:7] * h, self.qlim[:7, 0], self.qlim[:7, 1])
            rate = qdot_cmd[7:9]
            # Coulomb friction on the wire rate: the first stiction_rad_s of any command is lost.
            rate = np.sign(rate) * np.maximum(np.abs(rate) - cfg.stiction_rad_s, 0.0)
            rate = np.where(self.stalled, 0.0, rate)
            self.motor = np.clip(self.motor + rate * h, -cfg.bend_limit_rad, cfg.bend_limit_rad)
            # Backlash: the section follows its wire only once the play is taken up.
            half = cfg.backlash_rad / 2
            wire = self.motor + self.slip
            u = self.q[7:9]
            u = np.where(wire - u > half, wire - half, u)
            u = np.where(wire - u < -half, wire + half, u)
            self.q[7:9] = np.clip(u, -cfg.bend_limit_rad, cfg.bend_limit_rad)
