"""The controller's model of the drive: delay, lag, friction and play, forwards and inverted.

What the controller knows of a drive beyond its Jacobian, measured by the
start-up identification or given from a calibration, in each actuator's own
units: the loop's delay D (frames from a command to the first image that shows
it), a first-order lag of the actuators' velocity, Coulomb friction (rate lost)
and backlash (play before the output follows a reversal; wires driven from a
metre away, paper §IV-B). Nothing is assumed about the units.

Forwards, the model runs every command through lag, friction and play, and
stores the output motion it makes per frame: the newest image shows the spot as
it was before the last D - 1 frames of motion, so the spot now is the
measurement plus J times that unseen motion (a Smith predictor, in image space).

Inverted, it turns the output rates the servo task wants into the command that
makes them: the extra motor motion that takes up the play when an output must
reverse, the friction it will lose, and more at first for a lagging drive.
"""

from __future__ import annotations

from collections import deque

import numpy as np

__all__ = ["DriveModel", "FrictionEstimator", "DelayWatch", "MAX_LOOP_DELAY_S"]

#: The longest loop delay (camera plus drive) the identification and the delay watch try, and the
#: model keeps motion for, by default (``ControlConfig.max_delay_s``): 12 frames at the paper's 25
#: frames/s. At 0.24 s, as before 2026-12-22, a camera of 6 frames' latency (a loop of 7) was read
#: as 6 and every such run failed (0-16 % treated at the time limit); at 0.48 s they complete.
MAX_LOOP_DELAY_S = 0.48


class DriveModel:
    """Per-actuator model of delay, lag, friction and play (see the module docstring).

    Args:
        n: actuators.
        dt_s: frame period.
        delay_frames: D >= 1.
        lag_s: first-order lag of each actuator's velocity (seconds; 0: none).
        backlash: (n,) play, full width, in the actuators' units.
        stiction: (n,) rate lost to friction, units/s.
        share: how much of the play the inverse takes up (1: all of it).
    """

    def __init__(self, n: int, dt_s: float, delay_frames: int = 2, lag_s: float = 0.0, backlash=None,
                 stiction=None, share: float = 1.0, substeps: int = 4, max_delay_s: float = MAX_LOOP_DELAY_S):
        self.n = int(n)
        self.dt = float(dt_s)
        self._sub = int(substeps)
        self.share = float(share)
        self._rate = np.zeros(self.n)  # lagged motor rate
        self._motor = np.zeros(self.n)
        self._out = np.zeros(self.n)
        self._side = np.zeros(self.n)
        self._last_dir = np.zeros(self.n)  # sign of each motor's latest motion (0: never moved)
        self.configure(delay_frames, lag_s, backlash, stiction)
        self._scale = np.full(self.n, 1e-300)
        # Long enough for the longest delay tried at any frame rate, with room to spare.
        keep = max(16, int(np.ceil(float(max_delay_s) / self.dt)) + 8)
        self._motion: deque[np.ndarray] = deque(maxlen=keep)
        self._sensitivity: deque[np.ndarray] = deque(maxlen=keep)
        self._sens = np.zeros(self.n)
        # Per frame, how much more the outputs would have moved had the drive run the command before
        # again (an answer that reached it late, untold): what the gate must allow for until an image shows it.
        self._late: deque[np.ndarray] = deque(maxlen=keep)
        self._cmd = np.zeros(self.n)  # the latest command pushed
        self._before = None  # the state before the latest push: what replace_last runs again from

    def configure(self, delay_frames: int | None = None, lag_s: float | None = None, backlash=None,
                  stiction=None) -> None:
        """Use newly measured (or calibrated) properties; None keeps the current one."""
        if delay_frames is not None:
            self.delay = max(1, int(delay_frames))
        if lag_s is not None:
            self.lag_s = max(0.0, float(lag_s))
        if backlash is not None or not hasattr(self, "b"):
            self.b = np.zeros(self.n) if backlash is None else np.broadcast_to(np.asarray(backlash, float),
                                                                               (self.n,)).copy()
            # A play learnt after the drive has moved (the identification measures it while the
            # model runs without one): each output sits at the edge of its play that its motor's
            # last motion pushed it to, not in the middle. Left in the middle, the model expected
            # the first motion to cross half a play and the inverse added that half as a jump;
            # a drive already at that edge ran ahead by it (family member 4866: 3 px of play, an
            # actuation fault 0.2 s into the procedure).
            self._out = self._motor - self._last_dir * (self.share * self.b / 2)
            self._side = self._last_dir.copy()
        if stiction is not None or not hasattr(self, "f"):
            self.f = np.zeros(self.n) if stiction is None else np.broadcast_to(np.asarray(stiction, float),
                                                                               (self.n,)).copy()

    @property
    def unseen_frames(self) -> int:
        """Frames of motion the newest image does not show yet (D - 1)."""
        return self.delay - 1

    # -- forwards ----------------------------------------------------------------------------
    def _run(self, cmd: np.ndarray, state=None):
        rate, motor, out = (self._rate, self._motor, self._out) if state is None else state
        rate, motor, out = rate.copy(), motor.copy(), out.copy()
        h = self.dt / self._sub
        a = 1.0 if self.lag_s <= 0 else 1.0 - np.exp(-h / self.lag_s)
        half = self.share * self.b / 2
        start = out.copy()
        sens = np.zeros(self.n)
        for _ in range(self._sub):
            rate = rate + a * (cmd - rate)
            slipping = np.abs(rate) > self.f
            net = np.sign(rate) * np.maximum(np.abs(rate) - self.f, 0.0)
            motor = motor + net * h
            engaged = (np.abs(motor - out) >= half - 1e-12) & slipping
            out = np.where(motor - out > half, motor - half, out)
            out = np.where(motor - out < -half, motor + half, out)
            # How this frame's output motion changes with each actuator's friction: -sign(rate) per
            # unit of time the output is driven (not inside its play, not stuck).
            sens -= np.where(engaged, np.sign(rate), 0.0) * h
        self._sens = sens
        return (rate, motor, out), out - start

    def push(self, cmd: np.ndarray) -> np.ndarray:
        """Run this frame's command through the model; returns the output motion it makes."""
        motor = self._motor
        cmd = np.asarray(cmd, float)
        self._before = (self._rate, self._motor, self._out, self._last_dir, self._sens, self._cmd)
        start = (self._rate, self._motor, self._out)
        (self._rate, self._motor, self._out), moved = self._run(cmd)
        sens = self._sens
        late = self._run(self._cmd, start)[1] if np.any(cmd != self._cmd) else moved
        self._sens = sens
        self._cmd = cmd.copy()
        step = self._motor - motor
        self._last_dir = np.where(step != 0.0, np.sign(step), self._last_dir)
        self._motion.append(moved)
        self._late.append(late - moved)
        self._sensitivity.append(self._sens.copy())
        return moved

    def replace_last(self, cmd: np.ndarray) -> np.ndarray:
        """The drive ran ``cmd`` over the latest frame, not the command pushed for it (an answer
        that reached the drive after its period began): run that frame again with ``cmd``."""
        if self._before is None or not self._motion:
            return self.push(cmd)
        self._rate, self._motor, self._out, self._last_dir, self._sens, self._cmd = self._before
        self._motion.pop()
        self._late.pop()
        self._sensitivity.pop()
        moved = self.push(cmd)
        self._late[-1] = np.zeros(self.n)  # known to have run: no longer a doubt
        return moved

    def friction_sensitivity_shown(self) -> np.ndarray | None:
        """d(output motion)/d(friction) per actuator for the frame the newest image shows, or None."""
        if len(self._sensitivity) < self.delay:
            return None
        return self._sensitivity[-self.delay]

    def preview(self, cmd: np.ndarray) -> np.ndarray:
        """The output motion ``cmd`` would make over this frame, without recording it."""
        return self.preview_both(cmd)[0]

    def preview_both(self, cmd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(output motion, motor motion) ``cmd`` would make over this frame, without recording it.
        They differ by what the model takes to go into the play (or come out of it)."""
        keep = self._sens
        (_, motor, _), moved = self._run(np.asarray(cmd, float), (self._rate, self._motor, self._out))
        self._sens = keep
        return moved, motor - self._motor

    def unseen(self) -> np.ndarray:
        """Output motion (units) the newest image does not show yet."""
        k = self.unseen_frames
        if k <= 0 or not self._motion:
            return np.zeros(self.n)
        return np.sum(list(self._motion)[-k:], axis=0)

    def unseen_late(self) -> np.ndarray:
        """(k, n): for each of the k frames the newest image does not show yet, oldest first, how
        much farther the outputs would be now (units) had that frame's answer reached the drive
        late, so that it ran the command before once more."""
        k = self.unseen_frames
        if k <= 0 or not self._late:
            return np.zeros((0, self.n))
        return np.array(list(self._late)[-k:])

    def late_shown(self) -> np.ndarray | None:
        """For the frame whose motion the newest image shows (:meth:`motion_shown`), how much
        farther the outputs would have moved had its answer reached the drive late; None while
        fewer frames are recorded."""
        if len(self._late) < self.delay:
            return None
        return self._late[-self.delay]

    def motion_shown(self) -> np.ndarray | None:
        """Output motion between the previous image and the newest one (the frame D ago), or None."""
        if len(self._motion) < self.delay:
            return None
        return list(self._motion)[-self.delay]

    def recent_motion(self, frames: int) -> np.ndarray | None:
        """(frames, n) output motion of the last ``frames`` frames, newest first (row d - 1: the
        frame a delay of d would show now), or None while fewer are recorded."""
        if len(self._motion) < frames:
            return None
        return np.array(list(self._motion)[::-1][:frames])

    def last(self) -> np.ndarray:
        """The output motion modelled for the most recent frame (units)."""
        return self._motion[-1].copy() if self._motion else np.zeros(self.n)

    def coasting(self) -> np.ndarray:
        """Motion still to come from the lag after the commands stop (units, roughly)."""
        return self._rate * self.lag_s

    # -- inverted ----------------------------------------------------------------------------
    def command_for(self, v: np.ndarray) -> np.ndarray:
        """The command that makes the outputs move at ``v`` (units/s) over the next frame."""
        v = np.asarray(v, float)
        half = self.share * self.b / 2
        gap = self._motor - self._out  # in [-half, half]
        self._scale = np.maximum(0.98 * self._scale, np.abs(v))
        # Reverse the play only for a deliberate reversal, not for feedback chatter around zero:
        # over-compensating a reversal makes the next correction reverse again, a limit cycle.
        decided = np.abs(v) > np.maximum(2 * self.f, 0.05 * self._scale)
        self._side = np.where(decided, np.sign(v), self._side)
        want = np.where(half > 0, self._side * half, gap)
        motor_rate = v + (want - gap) / self.dt
        motor_rate = motor_rate + np.sign(motor_rate) * self.f * (np.abs(motor_rate) > 1e-12)
        if self.lag_s <= 0:
            return motor_rate
        a = 1.0 - np.exp(-(self.dt / self._sub) / self.lag_s)
        m = self._sub
        geo = (1 - a) * (1 - (1 - a) ** m) / a  # sum of (1 - a)^j, j = 1..m
        return (motor_rate * m - geo * self._rate) / (m - geo)

    def reset(self) -> None:
        """Forget the motion history (the model's positions are kept)."""
        self._motion.clear()
        self._late.clear()
        self._sensitivity.clear()
        self._before = None


class FrictionEstimator:
    """Refines each actuator's friction from the motion seen while steering.

    Friction takes a rate from every moving actuator, in the direction of its motion: what the
    model predicts and what the image shows then differ by J diag(sensitivity) (f_true - f).
    Every ``every`` frames the last frames' residuals are fitted by ridge least squares for that
    difference, and ``gain`` of it is applied. Identification starts it; this keeps it right at the
    rates the procedure actually uses.
    """

    def __init__(self, n: int, every: int = 25, window: int = 150, gain: float = 0.5, ridge: float = 1e-3):
        self.n = int(n)
        self.every = int(every)
        self.gain = float(gain)
        self.ridge = float(ridge)
        self._rows: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=int(window))
        self._count = 0

    def observe(self, J: np.ndarray, sensitivity: np.ndarray, residual_px: np.ndarray) -> None:
        """One frame: the image Jacobian, the model's friction sensitivity, measured minus predicted motion."""
        if not np.any(sensitivity):
            return
        self._rows.append((np.asarray(J, float) * np.asarray(sensitivity, float)[None, :],
                           np.asarray(residual_px, float)))
        self._count += 1

    def update(self, model: "DriveModel", max_f: np.ndarray) -> bool:
        """Apply a correction to ``model.f`` when due; True when it changed."""
        if self._count < self.every or len(self._rows) < 2 * self.n:
            return False
        self._count = 0
        A = np.vstack([a for a, _ in self._rows])  # (2K, n)
        b = np.concatenate([r for _, r in self._rows])
        scale = float(np.mean(np.sum(A * A, axis=0))) or 1.0
        delta = np.linalg.solve(A.T @ A + self.ridge * scale * len(self._rows) * np.eye(self.n), A.T @ b)
        model.f = np.clip(model.f + self.gain * delta, 0.0, max_f)
        return True


class DelayWatch:
    """The loop's delay checked against the image, for a drive whose delay nobody measured.

    With a given Jacobian and no ``latency_frames``, the model assumes one frame of camera
    latency. A loop told one frame too many predicts motion the image already shows, and the
    feedback fights its own echo: a limit cycle at half the frame rate that raises no fault (a
    plant without latency: the spot swung 7 px every frame and never reached the path). Every
    frame the watch is given the spot motion measured and, for each delay D of ``1..max_delay``,
    the motion the model made D frames ago (J times :meth:`DriveModel.recent_motion`, px); every
    ``every_s`` it asks which D explains the last ``window_s`` best. Only px enter, so nothing
    depends on the actuators' units.
    """

    def __init__(self, dt_s: float, max_delay: int | None = None, window_s: float = 2.0, every_s: float = 0.5,
                 min_motion_px: float = 10.0, margin: float = 0.5, cap_px: float = 5.0,
                 max_delay_s: float = MAX_LOOP_DELAY_S):
        self.max_delay = max(6, int(round(max_delay_s / dt_s))) if max_delay is None else int(max_delay)
        self.window = max(8, int(round(window_s / dt_s)))
        self.every = max(1, int(round(every_s / dt_s)))
        self.min_motion_px = float(min_motion_px)
        self.margin = float(margin)
        self.cap_px = float(cap_px)
        self._seen: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=self.window)
        self._since = 0

    def measured(self, moved_px: np.ndarray | None, made_px: np.ndarray | None) -> None:
        """The spot motion measured between the last two images and (max_delay, 2) the motion the
        model made 1..max_delay frames ago (None, either: not measured, or a period that is no
        evidence: a missed period, a spot partly hidden)."""
        self._since += 1
        if moved_px is not None and made_px is not None:
            self._seen.append((np.asarray(moved_px, float).copy(), np.asarray(made_px, float)))

    def costs(self) -> np.ndarray | None:
        """Sum of squared misfit (px^2) of each delay 1..max_delay over the window, or None when
        the window holds too little motion to tell them apart."""
        if len(self._seen) < self.window // 2:
            return None
        moved = np.array([m for m, _ in self._seen])  # (frames, 2)
        made = np.array([pr for _, pr in self._seen])  # (frames, max_delay, 2)
        if float(np.hypot(made[:, 0, 0], made[:, 0, 1]).sum()) < self.min_motion_px:
            return None
        # Each frame's misfit is capped: a knock's jump counts the same against every delay.
        misfit = np.minimum(np.sum((moved[:, None, :] - made) ** 2, axis=2), self.cap_px ** 2)
        return misfit.sum(axis=0)

    def check(self, delay: int) -> int | None:
        """A better delay than ``delay`` (frames) when the image clearly says so, else None."""
        if self._since < self.every:
            return None
        self._since = 0
        c = self.costs()
        if c is None:
            return None
        best = int(np.argmin(c)) + 1
        if best != delay and c[best - 1] < self.margin * c[min(delay, self.max_delay) - 1]:
            self._seen.clear()  # what follows is judged with the new delay's commands
            return best
        return None
