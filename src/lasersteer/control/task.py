"""The visual servoing task, in the spirit of ViSP's ``vpServo``.

The feature is the spot's image position s (pixels); the interaction matrix
(here the image Jacobian J = L_s K, 2 x n: eq. 9-11 of the paper, which for a
spot on a fixed surface reduce to this map) relates actuator rates to the
feature's velocity, s_dot = J q_dot. The task computes

    q_dot = J+ (s*_dot - lambda e) + (I - J+ J) q_dot_2,    e = s - s*,

with J+ a weighted Moore-Penrose pseudo-inverse (each actuator's cost in W),
computed by SVD so that it reports its rank and conditioning, and q_dot_2 a
secondary task run in the null space (ViSP's ``secondaryTask``). The result is
scaled uniformly (its direction kept) so that no actuator exceeds its declared
velocity limit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Pinv", "weighted_pinv", "ServoTask", "saturate"]


@dataclass(frozen=True, eq=False)
class Pinv:
    """A pseudo-inverse and what it says about the matrix.

    matrix: (n, 2) J+; rank: singular values kept; condition: largest over smallest kept
    singular value (of J W^-1/2); singular_values: all of them, largest first.
    """

    matrix: np.ndarray
    rank: int
    condition: float
    singular_values: np.ndarray


def weighted_pinv(J: np.ndarray, weights: np.ndarray | None = None, rcond: float = 1e-3) -> Pinv:
    """J+_W = W^-1/2 (J W^-1/2)+ by SVD: the least-cost rates (cost q_dot^T W q_dot) that achieve a feature velocity.

    Singular values under ``rcond`` times the largest are dropped, relative to the matrix's own
    scale, so the threshold means the same whatever the actuators' units.
    """
    J = np.asarray(J, float)
    n = J.shape[1]
    w = np.ones(n) if weights is None else np.asarray(weights, float)
    s_w = 1.0 / np.sqrt(w)
    U, S, Vt = np.linalg.svd(J * s_w[None, :], full_matrices=False)
    keep = S > rcond * (S[0] if len(S) and S[0] > 0 else 1.0)
    rank = int(keep.sum())
    inv = np.where(keep, 1.0 / np.where(keep, S, 1.0), 0.0)
    pinv = (s_w[:, None] * Vt.T) @ (inv[:, None] * U.T)
    cond = float(S[0] / S[keep][-1]) if rank else float("inf")
    return Pinv(pinv, rank, cond, S)


def saturate(v: np.ndarray, max_rate: np.ndarray) -> np.ndarray:
    """Scale ``v`` uniformly so that |v_i| <= max_rate_i (the motion's direction is kept)."""
    ratio = float(np.max(np.abs(v) / np.maximum(max_rate, 1e-300)))
    return v / ratio if ratio > 1.0 else v


class ServoTask:
    """e = s - s*; q_dot = J+ (s*_dot - lambda e) + (I - J+ J) q_dot_2, saturated to ``max_rate``.

    Args:
        gain: lambda, 1/s (a feature error of 1 px asks for lambda px/s).
        weights: each actuator's cost in the pseudo-inverse (default 1).
        max_rate: each actuator's velocity limit in its own units per second (None: no limit).
        rcond: relative singular-value threshold of the pseudo-inverse.
    """

    def __init__(self, gain: float, weights=None, max_rate=None, rcond: float = 1e-3):
        self.gain = float(gain)
        self.weights = None if weights is None else np.asarray(weights, float)
        self.max_rate = None if max_rate is None else np.asarray(max_rate, float)
        self.rcond = float(rcond)
        self.J: np.ndarray | None = None
        self.last: Pinv | None = None
        self.error = np.zeros(2)
        self.saturated = False

    def set_interaction(self, J: np.ndarray) -> None:
        """The interaction matrix (image Jacobian) to use from now on, (2, n)."""
        self.J = np.asarray(J, float)
        self.last = weighted_pinv(self.J, self.weights, self.rcond)

    def compute(self, s: np.ndarray, s_star: np.ndarray, s_star_dot: np.ndarray | None = None,
                secondary: np.ndarray | None = None, extra_px_s: np.ndarray | None = None) -> np.ndarray:
        """Actuator rates for feature ``s``, desired ``s_star`` moving at ``s_star_dot`` (px/s).

        ``extra_px_s`` adds an image velocity (an integral term, say) to the task's.
        """
        if self.J is None or self.last is None:
            raise RuntimeError("ServoTask.compute before set_interaction")
        self.error = np.asarray(s, float) - np.asarray(s_star, float)
        v_img = -self.gain * self.error
        if s_star_dot is not None:
            v_img = v_img + np.asarray(s_star_dot, float)
        if extra_px_s is not None:
            v_img = v_img + np.asarray(extra_px_s, float)
        P = self.last.matrix
        v = P @ v_img
        if secondary is not None:
            v = v + (np.eye(P.shape[0]) - P @ self.J) @ np.asarray(secondary, float)
        self.saturated = False
        if self.max_rate is not None:
            out = saturate(v, self.max_rate)
            self.saturated = out is not v
            v = out
        return v

    def rates_for(self, v_img: np.ndarray) -> np.ndarray:
        """The least-cost rates for an image velocity (px/s), not saturated."""
        return self.last.matrix @ np.asarray(v_img, float)
