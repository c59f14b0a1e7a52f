"""Estimating the image Jacobian without a model: start-up identification, then online secant updates.

Nothing here knows an actuator's units. The identification is told only each
actuator's declared velocity limit (units/s) and the frame period; it derives
its steps from them and grows them until the spot moves measurably. For every
actuator in turn it commands pulses (held 40 ms, ``pulse_s``) and watches the spot:

* noise: the spot's scatter while nothing moves (the first frames), which sets
  what "measurably" means (a few px, at least 20 sigma);
* growth: pulses of 5 %, 15 %, 45 %, ... of a frame's full-rate motion until one
  moves the spot that far (or the limit is reached);
* measurement: +, +, -, -, + pulses of that size. The clean ones (same direction
  as the one before) give the column of J (displacement over commanded motion);
  a reversal moves the spot less by the actuator's play, so
  play = step (1 - |reversal| / |clean|); each pulse waits until the spot settles and,
  once a lag is measured, until the drive's input has made 99 % of its motion (a slow drive's
  tail, cut short, creeps into the next pulse and overstates the play); the 1 % left of the
  pulse before is taken out of each pulse's measurement by the fitted model;
* delay, lag and friction: the clean pulses' per-frame traces are fitted by a pure delay of
  D frames (camera plus drive), a first-order lag tau and Coulomb friction (kept where it
  loses more than the noise through the whole lagged motion), which the latency predictor
  and the friction compensation then use.

:class:`Broyden` then refines J online from the frames with enough motion (a Kalman filter on
its entries by default, Broyden's fixed-share update as the alternative), and
keeps a running estimate of its own prediction error (the innovation's scale),
which the fault monitor uses as its yardstick.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["IdentificationResult", "Identification", "Broyden", "ImageCorrection", "fit_delay_lag"]


@dataclass(frozen=True, eq=False)
class IdentificationResult:
    """What the start-up identification measured.

    jacobian: (2, n) px per actuator unit; backlash: (n,) play per actuator, its units;
    stiction: (n,) rate each actuator loses to friction, its units/s;
    delay_frames: frames from a command to the first image that shows it (camera + drive);
    lag_s: first-order lag of the drive; noise_px: the spot measurement's scatter (1-sigma);
    usable: (n,) actuators whose pulses moved the spot measurably; duration_s;
    rejected_pulses: pulses measured again because a frame period during them was not the
    nominal one (a command answered late lasts longer than the pulse it was meant to be).
    """

    jacobian: np.ndarray
    backlash: np.ndarray
    stiction: np.ndarray
    delay_frames: int
    lag_s: float
    noise_px: float
    usable: np.ndarray
    duration_s: float
    rejected_pulses: int = 0


#: The lag is modelled in the same steps as :class:`lasersteer.control.drive.DriveModel` runs it, so
#: that the lag fitted here is the one that reproduces the traces there.
_SUBSTEPS = 4


#: A pulse is not settled before the drive's input has made this share of its motion: a pulse cut
#: short leaves its tail to creep into the next one's trace, which makes a reversal look shorter
#: and a clean pulse longer than they are, so that their difference overstates the play.
_SETTLED_SHARE = 0.99


def _lag_response(delay: int, lag_s: float, dt_s: float, frames: int, substeps: int = _SUBSTEPS,
                  pulse_frames: int = 1) -> np.ndarray:
    """Cumulative share of a rate pulse (``pulse_frames`` frames long) seen by the measurement j
    frames after it starts, j = 1..frames.

    The measurement j frames after the command shows the motion up to the end of frame j - delay
    (frame 0 is the pulse's first), ``delay`` >= 1 counting the frame the command runs in."""
    h = dt_s / substeps
    a = 1.0 if lag_s <= 0 else 1.0 - np.exp(-h / lag_s)
    rate, pos = 0.0, 0.0
    trace = []
    for k in range(frames + 1):
        cmd = 1.0 if k < pulse_frames else 0.0
        for _ in range(substeps):
            rate += a * (cmd - rate)
            pos += rate * h
        trace.append(pos / (dt_s * pulse_frames))
    # The measurement at frame j after the command shows the position at the end of frame j - delay.
    out = np.zeros(frames)
    for j in range(1, frames + 1):
        k = j - delay
        out[j - 1] = 0.0 if k < 0 else trace[min(k, frames)]
    return out


def _pulse_motion(rate: float, friction: float, lag_s: float, dt_s: float, frames: int | None = None,
                  substeps: int = _SUBSTEPS, pulse_frames: int = 1) -> float:
    """Output motion (units) of a command at ``rate`` held ``pulse_frames`` frames, through a lag and
    Coulomb friction, over the first ``frames`` frames from the pulse's start (None: the whole
    motion, to ten lags after the pulse's end, which leave e^-10 of it)."""
    h = dt_s / substeps
    a = 1.0 if lag_s <= 0 else 1.0 - np.exp(-h / lag_s)
    if frames is None:
        frames = pulse_frames + int(np.ceil(10.0 * max(lag_s, 0.0) / dt_s))
    r, pos = 0.0, 0.0
    for k in range(frames * substeps):
        cmd = rate if k < substeps * pulse_frames else 0.0
        r += a * (cmd - r)
        pos += max(abs(r) - friction, 0.0) * h
    return pos


def _pulse_traces(rates: np.ndarray, friction: np.ndarray, lags: np.ndarray, delay: int, dt_s: float,
                  frames: int, substeps: int = _SUBSTEPS, pulse_frames: int = 1) -> np.ndarray:
    """Output position seen j = 1..frames after the start of pulses held ``pulse_frames`` frames, for
    every (lag, friction) pair.

    Returns (L, F, P, frames): lags L, frictions F (units/s), pulses P at ``rates``.
    """
    h = dt_s / substeps
    a = np.where(lags > 0, 1.0 - np.exp(-h / np.maximum(lags, 1e-12)), 1.0)[:, None, None]
    f = np.asarray(friction, float)[None, :, None]
    r = np.zeros((len(lags), len(friction), len(rates)))
    pos = np.zeros_like(r)
    ends = []
    for k in range((frames + 1) * substeps):
        cmd = rates[None, None, :] if k < substeps * pulse_frames else 0.0
        r = r + a * (cmd - r)
        pos = pos + np.maximum(np.abs(r) - f, 0.0) * h
        if (k + 1) % substeps == 0:
            ends.append(pos.copy())
    ends = np.stack(ends, axis=-1)  # position at the end of frame m = 0..frames
    out = np.zeros(ends.shape[:-1] + (frames,))
    for j in range(1, frames + 1):
        m = j - delay
        if m >= 0:
            out[..., j - 1] = ends[..., min(m, frames)]
    return out


def fit_gain_friction_lag(rates: np.ndarray, traces: list[np.ndarray], delay: int, dt_s: float,
                          frictionless: bool = False, with_cost: bool = False, pulse_frames: int = 1):
    """Gain g (px/unit), friction f (units/s) and lag (s) that best explain pulse traces (px, along
    the actuator's direction, one per pulse at ``rates`` held ``pulse_frames`` frames), by least
    squares over a grid (``with_cost``: also the residual sum of squares, px^2)."""
    rates = np.asarray(rates, float)
    frames = min(len(t) for t in traces)
    seen = np.stack([np.asarray(t, float)[:frames] for t in traces])  # (P, frames)
    lags = np.linspace(0.0, 0.3, 61)

    def best(fr: np.ndarray):
        model = _pulse_traces(rates, fr, lags, delay, dt_s, frames, pulse_frames=pulse_frames)  # (L, F, P, frames)
        mm = np.sum(model * model, axis=(2, 3))
        ms = np.sum(model * seen[None, None], axis=(2, 3))
        g = ms / np.maximum(mm, 1e-300)
        cost = np.sum(seen * seen) - g * ms
        i, j = np.unravel_index(int(np.argmin(cost)), cost.shape)
        return float(g[i, j]), float(fr[j]), float(lags[i]), float(max(cost[i, j], 0.0))

    if frictionless:
        out = best(np.array([0.0]))
    else:
        # Coarse, then fine around the best: a small friction is a large share of what the motion
        # loses at the pulses' rates, and a coarse step (2 % of the rate) reads 0.004 as 0 or 0.006.
        coarse = np.linspace(0.0, 0.8 * float(rates.min()), 41)
        out = best(coarse)
        step = coarse[1] - coarse[0]
        fine = np.linspace(max(0.0, out[1] - step), out[1] + step, 21)
        refined = best(fine)
        out = refined if refined[3] <= out[3] else out
    return out if with_cost else out[:3]


def fit_delay_lag(traces: list[np.ndarray], dt_s: float, max_delay: int = 6,
                  lags_s: np.ndarray | None = None, pulse_frames: int = 1) -> tuple[int, float]:
    """Delay (frames) and lag (s) that best explain normalised pulse traces (cumulative share per
    frame of pulses held ``pulse_frames`` frames)."""
    lags = np.linspace(0.0, 0.3, 61) if lags_s is None else np.asarray(lags_s, float)
    best = (1, 0.0, np.inf)
    for d in range(1, max_delay + 1):
        for tau in lags:
            cost = 0.0
            for tr in traces:
                model = _lag_response(d, float(tau), dt_s, len(tr), pulse_frames=pulse_frames)
                cost += float(np.sum((tr - model) ** 2))
            if cost < best[2] - 1e-12:
                best = (d, float(tau), cost)
    return best[0], best[1]


class Identification:
    """The start-up identification's state machine; call :meth:`step` once per frame.

    Args:
        n: number of actuators.
        dt_s: frame period.
        max_rate: each actuator's declared velocity limit (units/s).
        target_px: a pulse must move the spot at least this far (or 20 noise sigmas).
        still_frames: frames at rest first, to measure the measurement's noise.
        max_wait_frames: longest wait for a pulse's motion to settle.
        give_up_s: a spot unseen this long ends the identification as failed (``failed`` says why).
        pulse_s: how long each pulse lasts (whole frames, at least one: ``pulse_frames``). Every
            frame count above, the delays tried and the waits after a lost spot scale with it, so
            that a faster camera sees the same pulses: a one-frame pulse at 60 frames/s moves the
            spot and loses to friction 2.4x less than at 25, and its friction went unmeasured
            (family member 4702 at 60 frames/s: friction 0.34 units/s read as none and as play, a
            limit cycle at 0.66 px of error against 0.22 px at 25 frames/s).
        max_delay_s: the longest loop delay (camera plus drive, seconds) the fits try.
    """

    #: The measured pulses (sign, share of the grown rate): clean ones follow one of the same sign,
    #: reversals one of the other sign. Two sizes tell friction (a rate lost whatever the command)
    #: from gain; every reversal is a full pulse, so that the play is taken up before a small clean
    #: one; the sequence nets to zero, so the spot ends where it began.
    #: Pulse lengths a usual loop takes to show a pulse (the longest delay tried before 2026-12-22).
    _USUAL_DELAY = 6
    #: Pulses in a row measured again for a late period before the identification gives up.
    MAX_REJECTED = 12

    SEQUENCE = ((1.0, 1.0), (1.0, 1.0), (-1.0, 1.0), (-1.0, 1.0), (1.0, 1.0), (-1.0, 1.0),
                (-1.0, 1 / 3), (1.0, 1.0), (1.0, 1 / 3), (-1.0, 1.0))

    def __init__(self, n: int, dt_s: float, max_rate, target_px: float = 4.0, still_frames: int = 6,
                 max_wait_frames: int = 20, give_up_s: float = 15.0, pulse_s: float = 0.04,
                 max_delay_s: float = 0.48):
        self.n = int(n)
        self.dt = float(dt_s)
        self.max_rate = np.broadcast_to(np.asarray(max_rate, float), (self.n,)).copy()
        self.target_px = float(target_px)
        #: Frames each pulse is held (``pulse_s`` in whole frames; 1 at 25 frames/s).
        self.pulse_frames = max(1, int(round(float(pulse_s) / self.dt)))
        P = self.pulse_frames
        self.still_frames = int(still_frames) * P
        self.max_wait = int(max_wait_frames) * P
        #: The longest loop delay tried (frames): ``max_delay_s`` in whole pulse lengths (12 frames
        #: at 25 frames/s; 14 at 60, where a pulse is two frames of 16.7 ms). A pulse waits this
        #: long until the first actuator's fit has told the delay.
        self.max_delay = max(1, int(round(float(max_delay_s) / (P * self.dt)))) * P
        self.give_up_s = float(give_up_s)
        self.J = np.zeros((2, self.n))
        self.backlash = np.zeros(self.n)
        self.stiction = np.zeros(self.n)
        self.usable = np.zeros(self.n, bool)
        self.finished = False
        self.result: IdentificationResult | None = None
        self.noise_px = 0.05
        self._frames = 0
        self._still: list[np.ndarray] = []
        self._i = 0
        self._share = np.full(self.n, 0.05)  # of one frame's motion at the full declared rate
        self._mode = "still"
        self._seq = -1  # -1: growing the pulse; 0..: index into SEQUENCE
        self._growth_sign = 1.0
        self._pulse_from: np.ndarray | None = None
        self._trace: list[np.ndarray] = []
        self._wait = 0
        self._disp: list[tuple[float, np.ndarray, np.ndarray]] = []  # (sign, displacement, trace)
        self._traces: list[np.ndarray] = []
        self._delay: int | None = None
        #: Frames after a pulse's start until the drive's input has made :data:`_SETTLED_SHARE` of its
        #: motion (the pulse, then the lag's tail), once a lag is measured.
        self._input_frames = 0
        self._fits: list[dict] = []
        self._blind = 0
        self._undone = False
        self._flip = 1.0
        self._last_cmd = 0.0
        self._spoiled = False
        self.rejected_pulses = 0
        self._nudges = 0
        self._rejected_in_row = 0
        self.failed: str | None = None
        #: This frame's command begins a pulse (the frame measured now is the one before it).
        self.pulse_began = False
        #: A growing pulse has just shown no motion of the spot measured (too small a pulse yet, a
        #: drive that does not move it, or a spot that is not the laser's); whoever reads it clears it.
        self.unmoved = False

    def _rate(self, i: int) -> float:
        return float(self._share[i] * self.max_rate[i])

    def step(self, meas: np.ndarray | None, irregular: bool = False) -> np.ndarray:
        """This frame's actuator rates, given the spot measured in it (None: not seen).

        ``irregular``: periods were missed or answered late before this frame: the commands held
        for another time than assumed, so a pulse under way is measured again rather than learnt
        from (after :attr:`MAX_REJECTED` in a row the identification fails, saying why).

        Nothing is commanded blind, but one thing: a pulse that took the spot out of sight (into
        a glint, say) is undone after a while, and the actuator is then measured the other way;
        if the spot is still hidden, it is stepped further along the actuator until it shows.
        """
        self._frames += 1
        self.pulse_began = False
        v = np.zeros(self.n)
        if self.finished or self.failed:
            return v
        if meas is None:
            self._blind += 1
            P = self.pulse_frames
            if self._mode == "watch" and 8 * P <= self._blind < 9 * P and not self._undone:
                v[self._i] = -self._last_cmd
                self._undone = self._blind == 9 * P - 1
            elif self._undone and self._blind >= 20 * P and (self._blind - 20 * P) % (12 * P) < P and self._last_cmd:
                # Still hidden where the undo left it (the undo falls short by the play and the
                # friction, often onto the glint that hid it): step along the same actuator, each
                # time one pulse further the other way (+1, -2, +3 ...), until the spot shows.
                if (self._blind - 20 * P) % (12 * P) == 0:
                    self._nudges += 1
                v[self._i] = (-1) ** self._nudges * self._nudges * self._last_cmd
            if self._blind * self.dt > self.give_up_s:
                self.failed = (f"the spot was not seen for {self.give_up_s:.0f} s during the start-up identification "
                               "(hidden by a glint, or out of view): check the aiming laser and the view")
            return v
        if self._blind:
            blind, undone = self._blind, self._undone
            self._blind, self._undone, self._nudges = 0, False, 0
            if self._mode == "watch":
                # The pulse's trace has a gap: measure it again (the other way if it was undone).
                if undone:
                    self._flip = -self._flip
                    self._seq = -1
                    self._disp = []
                self._mode = "pulse"
                return v
            del blind
        meas = np.asarray(meas, float)
        if self._mode == "still":
            self._still.append(meas)
            if len(self._still) >= self.still_frames:
                pts = np.array(self._still)
                self.noise_px = float(max(np.sqrt(np.mean(np.var(pts, axis=0))), 0.02))
                self._mode = "pulse"
            return v
        if self._mode == "pulse":
            self._pulse_from = meas
            self._trace = []
            self._wait = 0
            sign, size = (self._growth_sign, 1.0) if self._seq < 0 else self.SEQUENCE[self._seq]
            v[self._i] = self._flip * sign * size * self._rate(self._i)
            self._last_cmd = v[self._i]
            self._mode = "watch"
            self.pulse_began = True
            return v
        self._trace.append(meas - self._pulse_from)
        self._wait += 1
        if self._wait < self.pulse_frames:
            v[self._i] = self._last_cmd  # the pulse is held for its whole length
        # Only while the pulse moves the spot does a period's length matter: the first ones are the
        # pulse's own duration, the next few time its motion; once at rest the spot waits as well.
        moving = (self._delay if self._delay is not None else 3 * self.pulse_frames) + self.pulse_frames
        self._spoiled |= bool(irregular) and self._wait <= moving
        if self._settled():
            if self._spoiled:
                # The same pulse again, from here: its trace measured a drive held for another time.
                self._spoiled = False
                self.rejected_pulses += 1
                self._rejected_in_row += 1
                self._mode = "pulse"
                if self._rejected_in_row > self.MAX_REJECTED:
                    self.failed = (f"{self._rejected_in_row} pulses in a row were answered late (frames missed or "
                                   "arriving late): the drive cannot be identified on this loop; give the "
                                   "steering its own cores, or a faster image transport")
                return v
            self._rejected_in_row = 0
            self._pulse_done(np.array(self._trace))
            self._mode = "pulse" if not self.finished else "done"
        return v

    def _settled(self) -> bool:
        """Whether the spot has stopped moving after the pulse (three quiet pulse lengths). Until the
        delay is known, a pulse waits as long as a usual loop takes to show it (six pulse lengths)
        and, where nothing has moved by then, as long as the slowest loop tried (``max_delay``)."""
        tr = self._trace
        if self._wait >= self.max_wait:
            return True
        P = self.pulse_frames
        # The delay, then two pulse lengths, or until the drive's input has made its motion, the
        # longer: after a reversal the input crosses the play first and the spot sits still, which
        # the quiet test below would take for settled. The loop delay is counted in frames and the
        # lag in seconds, so at a faster camera the delay shrinks and the lag does not (family
        # member 4763 at 60 frames/s: reversals cut short before the spot moved, their motion
        # spilt into the next pulse, and friction of 1.5 units/s was read as none and as play).
        delay = self._delay
        if delay is None:
            # Waiting the slowest loop's delay for every pulse would add 2.6 s to the median
            # identification (family seeds 0-39): only a pulse that has shown nothing waits it.
            delay = min(self._USUAL_DELAY * P, self.max_delay)
            if self._wait >= delay and not any(float(np.hypot(*t)) > 3.0 * self.noise_px for t in tr):
                delay = self.max_delay
        min_wait = delay + max(2 * P, self._input_frames - 1)
        if self._wait < min_wait or len(tr) < 3 * P + 1:
            return False
        moved = float(np.hypot(*tr[-1]))
        # Quiet over the last three pulse lengths, not three frames: at a faster frame rate a lag's
        # tail creeps less per frame, and a pulse cut short of it spoils the next one's trace.
        steps = [float(np.hypot(*(tr[-1 - (k - 1) * P] - tr[-1 - k * P]))) for k in (1, 2, 3)]
        return max(steps) < max(2 * self.noise_px, 0.02 * moved)

    def _threshold(self) -> float:
        return max(self.target_px, 20.0 * self.noise_px)

    def _pulse_done(self, trace: np.ndarray) -> None:
        i = self._i
        disp = trace[-1]
        if self._seq < 0:
            # Growth, alternating in sign so that the spot does not wander off.
            self.unmoved = float(np.hypot(*disp)) < self._threshold()
            if self.unmoved and self._share[i] < 1.0:
                self._share[i] = min(1.0, self._share[i] * 3.0)
                self._growth_sign = -self._growth_sign
                return
            self._seq = 0
            self._disp = []
            if self._delay is None and not self._input_frames:
                # The first actuator's measured pulses: its last growth pulse tells the lag for their
                # waits (the fits refine it); a growth pulse may be a reversal, which only delays its
                # start and so errs on the longer wait.
                total = float(np.hypot(*disp))
                along = trace @ (disp / max(total, 1e-12)) / max(total, 1e-12)
                _, lag_s = fit_delay_lag([along], self.dt, self.max_delay, pulse_frames=self.pulse_frames)
                self._input_frames = self._frames_to_settle(lag_s)
            return
        sign, share = self.SEQUENCE[self._seq]
        self._disp.append((self._flip * sign, share, disp, trace))  # the sign as commanded
        self._seq += 1
        if self._seq >= len(self.SEQUENCE):
            self._finish_actuator()

    def _finish_actuator(self) -> None:
        i = self._i
        rate = self._rate(i)
        d = self._disp  # (sign, share, displacement, trace)
        signs = [sg for sg, _, _, _ in d]
        clean = [k for k in range(1, len(d)) if signs[k] == signs[k - 1]]
        rev = [k for k in range(1, len(d)) if signs[k] != signs[k - 1]]
        big = [k for k in clean if d[k][1] == 1.0]
        direction = np.mean([d[k][2] * signs[k] for k in big], axis=0)
        size = float(np.mean([np.hypot(*d[k][2]) for k in big]))
        self.usable[i] = size >= 6.0 * self.noise_px
        if not self.usable[i]:
            self.J[:, i] = 0.0
            self._next_actuator()
            return
        u = direction / max(float(np.hypot(*direction)), 1e-12)
        for k in big:
            tr = d[k][3]
            total = float(tr[-1] @ u) * signs[k]
            if abs(total) > 6.0 * self.noise_px:
                self._traces.append((tr @ u) * signs[k] / total)
        # Gain, friction and lag together from the clean pulses' traces, both sizes: the spot's
        # motion = g x (a one-frame pulse at that rate, less what friction takes, through the lag).
        # Friction cuts a lagged pulse's tail short, which alone would read as less lag; a longer
        # lag can pass for a frame less of delay: every delay is tried, the drive's is chosen from
        # all the actuators' fits at the end.
        rates = np.array([d[k][1] * rate for k in clean])
        traces = [np.abs(d[k][3] @ u) for k in clean]
        P = self.pulse_frames
        costs = [fit_gain_friction_lag(rates, traces, D, self.dt, with_cost=True, pulse_frames=P)[3]
                 for D in range(1, self.max_delay + 1)]
        self._fits.append({"i": i, "u": u, "rates": rates, "traces": traces, "costs": np.array(costs),
                           "prev": [(d[k - 1][1] * rate, len(d[k - 1][3])) for k in clean],
                           "rev": [(d[k][1] * rate, abs(float(d[k][2] @ u)), len(d[k][3]), d[k - 1][1] * rate,
                                    len(d[k - 1][3])) for k in rev if d[k][1] == 1.0],
                           "rate": rate})
        best = int(np.argmin(costs)) + 1  # this actuator's delay; the drive's is chosen at the end
        if self._delay is None:
            self._delay = best  # for the next pulses' waits
        g, f, lag = self._fit_actuator(self._fits[-1], best)
        if g is None:
            self.usable[i] = False
            self.J[:, i] = 0.0
            self._next_actuator()
            return
        self._set_actuator(i, u, g, f, lag, self._fits[-1], best)
        lags = [fit["lag"] for fit in self._fits if "lag" in fit]
        self._input_frames = self._frames_to_settle(float(np.median(lags)))
        self._next_actuator()

    def _frames_to_settle(self, lag_s: float) -> int:
        """Frames from a pulse's start until the drive's input has made :data:`_SETTLED_SHARE` of its
        motion through a lag of ``lag_s`` (at most the longest wait)."""
        share = _lag_response(1, lag_s, self.dt, self.max_wait, pulse_frames=self.pulse_frames)
        return int(np.argmax(share >= _SETTLED_SHARE)) + 1 if share[-1] >= _SETTLED_SHARE else self.max_wait

    def _fit_actuator(self, fit: dict, delay: int):
        """(gain, friction, lag) of one actuator's pulses at ``delay``; (None, ...) when unusable."""
        rates, traces = fit["rates"], fit["traces"]
        P = self.pulse_frames
        g, f, lag = fit_gain_friction_lag(rates, traces, delay, self.dt, pulse_frames=P)
        slow = float(np.min(rates))
        lost_px = g * (_pulse_motion(slow, 0.0, lag, self.dt, pulse_frames=P)
                       - _pulse_motion(slow, f, lag, self.dt, pulse_frames=P))
        frictionless = lost_px < 4.0 * self.noise_px
        if frictionless:
            # Friction that loses less than the measurement can tell is not friction: refit without.
            # What it loses is counted through the lag, on the slowest pulse: the lagged motion lasts
            # several lags, and friction takes its share all that time (counted over the pulse's own
            # frames only, 99 ms of lag at 60 frames/s lost 0.1 px where the slow pulses lost 0.8 px:
            # family member 4819's friction of 0.43 units/s was read as none and its gain as half).
            g, f, lag = fit_gain_friction_lag(rates, traces, delay, self.dt, frictionless=True, pulse_frames=P)
        if not (np.isfinite(g) and g * fit["rate"] * self.dt * P >= 6.0 * self.noise_px):
            return None, None, None  # the pulses' motion cannot be told from the noise
        if lag > 0:
            # Each clean pulse follows one the same way whose input still moves (1 % of its motion
            # after the 99 % wait, 3 % of a third-size pulse's): that tail, as this fit predicts
            # it, is taken out and the pulses fitted again. Left in, it read gains 1-1.5 % high
            # at 60 frames/s on a 120 ms lag, and the plays (a reversal less a clean pulse) 1 % of
            # a pulse high with them.
            traces = [tr - g * self._tail(r0, n0, len(tr), f, lag, delay) for tr, (r0, n0) in zip(traces, fit["prev"])]
            g2, f2, lag2 = fit_gain_friction_lag(rates, traces, delay, self.dt, frictionless=frictionless,
                                                 pulse_frames=P)
            if np.isfinite(g2) and g2 > 0:
                g, f, lag = g2, f2, lag2
        return g, f, lag

    def _tail(self, rate: float, n0: int, frames: int, friction: float, lag_s: float, delay: int) -> np.ndarray:
        """(frames,) motion (units) of a pulse at ``rate`` measured ``n0`` frames that the next
        pulse's measurements 1..frames still show."""
        n0 = max(int(n0), 1)
        seen = _pulse_traces(np.array([rate]), np.array([friction]), np.array([lag_s]), delay, self.dt,
                             n0 + frames, pulse_frames=self.pulse_frames)[0, 0, 0]
        return seen[n0:] - seen[n0 - 1]

    def _set_actuator(self, i: int, u: np.ndarray, g: float, f: float, lag: float, fit: dict, delay: int) -> None:
        self.J[:, i] = g * u
        self.stiction[i] = f
        fit["lag"] = lag
        # A reversal moves the spot less, by the play it takes up first: against what a clean pulse
        # would have moved by the reversal's last measurement (n frames after its start, showing the
        # motion up to n - delay + 1 frames from its start: a slow drive's tail still creeps on then),
        # less what is left of the pulse before it (whose input still moves the other way when the
        # reversal starts, 1 % of its motion after the 99 % wait, and must be undone as well): the
        # part of its tail the reversal's window shows, as the clean pulses' refit takes it out. The
        # whole motion against the bare reversal overstated member 4772's plays by 1-2 % of a pulse
        # at 60 frames/s; a fixed 12 frames per frame of pulse left out 3-5 % of a 120 ms lag's motion.
        P = self.pulse_frames

        def seen_by(rate_: float, n: int) -> float:
            return _pulse_motion(rate_, f, lag, self.dt, frames=max(n - delay + 1, 1), pulse_frames=P)

        lost = [max(0.0, seen_by(r, n) - self._tail(r0, n0, n, f, lag, delay)[-1] - seen / g)
                for r, seen, n, r0, n0 in fit["rev"]]
        play = float(np.mean(lost)) if lost else 0.0
        # Under 5 % of a pulse, or within the noise, the difference is not play (what is left of
        # the tails and of the friction's misfit; 15 % until the pulses waited out their tails, which
        # dismissed plays of 0.4-1.3 px on strong actuators).
        full = _pulse_motion(fit["rate"], f, lag, self.dt, pulse_frames=P)
        self.backlash[i] = play if play > 0.05 * full and play * g > 4.0 * self.noise_px else 0.0

    def _next_actuator(self) -> None:
        self._i += 1
        self._seq = -1
        self._growth_sign = 1.0
        self._flip = 1.0
        if self._i >= self.n:
            self._finish()

    def _finish(self) -> None:
        delay = 2
        if self._fits:
            # One drive, one delay: the one that explains every actuator's pulses best (each
            # actuator's costs normalised, so that a strong actuator does not outvote the rest).
            total = sum(f["costs"] / max(float(f["costs"].min()), 1e-12) for f in self._fits)
            delay = int(np.argmin(total)) + 1
            for fit in self._fits:
                g, f, lag = self._fit_actuator(fit, delay)
                if g is not None:
                    self._set_actuator(fit["i"], fit["u"], g, f, lag, fit, delay)
        lags = [f["lag"] for f in self._fits if "lag" in f]
        # One drive, one lag: the median of the actuators' (a robust pooled estimate).
        lag = float(np.median(lags)) if lags else 0.0
        self.finished = True
        self.result = IdentificationResult(self.J.copy(), self.backlash.copy(), self.stiction.copy(), int(delay),
                                           float(lag), float(self.noise_px), self.usable.copy(),
                                           self._frames * self.dt, int(self.rejected_pulses))


@dataclass
class Broyden:
    """Online updates of the image Jacobian from the motion seen, and the scale of its prediction error.

    The Jacobian is not one matrix across the view (a bending tool's, a lens's): it is modelled as
    varying linearly with the spot's position, J(s) = J0 + Jx (x - x0) / L + Jy (y - y0) / L, around
    the point where it was identified, and all three are learnt together by minimum-change (Broyden)
    updates of the extended matrix [J0 Jx Jy], whose regressor is the actuator motion and the same
    motion times the spot's offset. A constant Jacobian is the special case Jx = Jy = 0.

    The secant is taken over several frames: motions are summed until they are predicted to move
    the spot at least ``min_px`` (the spot measurement's few-tenths-of-a-pixel bias would
    otherwise steer a per-frame secant), then the estimate moves by ``gain`` of the secant's error.
    ``weights``: each actuator's cost (the servo task's), which spreads the correction: the cheap
    actuators that do the work learn, an expensive arm joint's column hardly moves.
    ``innovation_px`` is a robust running scale (px per frame) of measured-minus-predicted motion,
    the estimate's own uncertainty.

    ``kalman``: each secant is instead a Kalman measurement of the extended matrix (one covariance
    for both rows, which share the regressor). The prior (``prior_rel``, ``spatial_rel``) and the
    drift per 100 px of the spot's travel (``drift_rel``) are shares of each column's identified
    norm, so no actuator unit enters (nor ``weights``: the prior spreads the correction);
    ``secant_noise_px`` is one secant's measurement error. Where
    Broyden moves a fixed share of each error along the motion, the filter weighs it by what it
    already knows: a column measured often moves little, a direction seldom excited learns fast,
    and the spatial terms converge instead of chasing each secant (on the Panda + tool's tune
    seeds, mean path error 18.4 -> 16.3 µm; RESULTS.md, closed loop).
    """

    J: np.ndarray
    gain: float = 0.3
    min_px: float = 6.0
    innovation_px: float = 0.3
    weights: np.ndarray | None = None
    origin_px: np.ndarray | None = None
    scale_px: float = 100.0
    spatial: bool = True
    kalman: bool = False
    prior_rel: float = 0.1
    spatial_rel: float = 0.2
    drift_rel: float = 0.1
    secant_noise_px: float = 1.0
    #: Kalman only: a secant whose error exceeds this many of its predicted standard deviations
    #: is not learnt from (None: every secant is). A drive that stalls in the middle of a secant
    #: shows motion the filter would otherwise read as a smaller Jacobian.
    gate_sigmas: float | None = None
    #: A secant whose measured motion is less or more than these shares of its predicted motion's
    #: length is not learnt from (None: every secant is): motion stopped or doubled is no
    #: calibration's error but a stall, a still spot taken for the laser's, or a slip, which the
    #: fault monitor judges.
    ratio_bounds: tuple[float, float] | None = None
    #: True: a secant is learnt from at once but stays provisional (with the ``stamp`` its
    #: :meth:`observe` was given) until :meth:`release` confirms it; :meth:`undo` (a fault that
    #: puts the image in doubt) or a secant refused returns the estimate to where it was before
    #: the first provisional one. A fault monitor objects to a false spot up to a second late;
    #: what that spot showed meanwhile is then not kept.
    provisional: bool = False
    #: Secants learnt from, and refused by ``gate_sigmas`` or ``ratio_bounds``.
    secants: int = field(default=0, init=False)
    refused: int = field(default=0, init=False)
    #: Times provisional secants were undone (``provisional``).
    undone: int = field(default=0, init=False)
    _theta: np.ndarray | None = field(default=None, init=False)
    _P: np.ndarray | None = field(default=None, init=False)
    _scale2: np.ndarray | None = field(default=None, init=False)
    _phi: np.ndarray | None = field(default=None, init=False)
    _ds: np.ndarray = field(default_factory=lambda: np.zeros(2), init=False)
    _frames: int = field(default=0, init=False)
    _held: list = field(default_factory=list, init=False)

    def __post_init__(self):
        n = self.J.shape[1]
        self._theta = np.hstack([self.J, np.zeros((2, n)), np.zeros((2, n))])
        norms = np.linalg.norm(self.J, axis=0)
        # A column identified as not moving the spot still gets a floor: a hundredth of the
        # largest, so that it can learn if it turns out to move it after all.
        self._scale2 = np.maximum(norms, 1e-2 * max(float(norms.max()), 1e-12)) ** 2
        if self.origin_px is None:
            self.origin_px = np.zeros(2)

    def _features(self, dq: np.ndarray, at_px) -> np.ndarray:
        if not self.spatial or at_px is None:
            return np.concatenate([dq, np.zeros_like(dq), np.zeros_like(dq)])
        off = (np.asarray(at_px, float) - self.origin_px) / self.scale_px
        return np.concatenate([dq, dq * off[0], dq * off[1]])

    def at(self, xy_px) -> np.ndarray:
        """The Jacobian (2, n) at image position ``xy_px``."""
        n = self.J.shape[1]
        if not self.spatial or xy_px is None:
            return self._theta[:, :n].copy()
        off = (np.asarray(xy_px, float) - self.origin_px) / self.scale_px
        return self._theta[:, :n] + off[0] * self._theta[:, n:2 * n] + off[1] * self._theta[:, 2 * n:]

    def observe(self, dq: np.ndarray, ds: np.ndarray, learn: bool = True, at_px=None, stamp: float = 0.0) -> float:
        """Actuator motion ``dq`` (units) and the spot's measured motion ``ds`` (px) over one frame,
        with the spot near ``at_px``. Returns this frame's innovation (px). ``learn`` False (a fault,
        a jump) breaks the secant. ``stamp``: when (s), for a secant held ``provisional``."""
        dq = np.asarray(dq, float)
        ds = np.asarray(ds, float)
        phi = self._features(dq, at_px)
        pred = self._theta @ phi
        innov = float(np.hypot(*(ds - pred)))
        # A robust running scale: large innovations (a knock) move it only a little.
        self.innovation_px = 0.97 * self.innovation_px + 0.03 * min(innov, 4.0 * self.innovation_px)
        if not learn:
            self._phi, self._ds, self._frames = None, np.zeros(2), 0
            return innov
        self._phi = phi.copy() if self._phi is None else self._phi + phi
        self._ds = self._ds + ds
        self._frames += 1
        total = self._theta @ self._phi
        if np.hypot(*total) < self.min_px:
            if self._frames > 50:  # barely moving: start again
                self._phi, self._ds, self._frames = None, np.zeros(2), 0
            return innov
        phi_sum, ds_sum = self._phi, self._ds
        self._phi, self._ds, self._frames = None, np.zeros(2), 0
        if not self.provisional:
            self._learn(phi_sum, ds_sum)
        elif self._refuses(phi_sum, ds_sum):
            # Motion no calibration explains (a stall, a slip, a false spot): the secants learnt
            # just before it may have measured its beginning.
            self.refused += 1
            self.undo()
        else:
            before = (float(stamp), self._theta.copy(), None if self._P is None else self._P.copy(),
                      self.J.copy(), self.secants)
            self._learn(phi_sum, ds_sum)
            if self.secants != before[4] or not np.array_equal(self._theta, before[1]):
                self._held.append(before)
        return innov

    def _refuses(self, phi_sum: np.ndarray, ds_sum: np.ndarray) -> bool:
        """Whether :meth:`_learn` would refuse this secant now (``ratio_bounds``, ``gate_sigmas``),
        or it moved far more than predicted."""
        return self._moved_unlike(ds_sum, self._theta @ phi_sum) is not None or self._gate_refuses(phi_sum, ds_sum)

    def _moved_unlike(self, ds_sum: np.ndarray, total: np.ndarray) -> str | None:
        """'far': the spot moved far more than ``total`` predicts (no secant); 'ratio': its motion's
        length is outside ``ratio_bounds`` of the prediction's (refused); None: neither."""
        moved, predicted = float(np.hypot(*ds_sum)), float(np.hypot(*total))
        if moved > 3 * predicted + 10:
            return "far"
        if self.ratio_bounds is not None:
            lo, hi = self.ratio_bounds
            if not lo <= moved / max(predicted, 1e-12) <= hi:
                return "ratio"
        return None

    def _gate_refuses(self, phi_sum: np.ndarray, ds_sum: np.ndarray) -> bool:
        """Whether the Kalman update's gate (``gate_sigmas``) would refuse this secant now."""
        if self.kalman and self.gate_sigmas is not None and self._P is not None:
            err = ds_sum - self._theta @ phi_sum
            P = self._P + np.diag(self._drift(phi_sum))
            s = float(phi_sum @ P @ phi_sum) + self.secant_noise_px ** 2
            return float(err @ err) > 2.0 * self.gate_sigmas ** 2 * s
        return False

    @property
    def pending(self) -> int:
        """Provisional secants (``provisional``): learnt from, not yet confirmed."""
        return len(self._held)

    @property
    def confirmed(self) -> tuple[np.ndarray, np.ndarray | None]:
        """(J, covariance of [J0 Jx Jy] or None) as of the last confirmed secant."""
        if self._held:
            return self._held[0][3], self._held[0][2]
        return self.J, self._P

    def release(self, until: float) -> int:
        """Confirm the provisional secants stamped at or before ``until`` (s); returns how many."""
        n = 0
        while self._held and self._held[0][0] <= until:
            self._held.pop(0)
            n += 1
        return n

    def undo(self) -> int:
        """Return to the estimate before the first provisional secant, and drop the secant being
        summed (what they measured is in doubt); returns how many secants were undone."""
        n = len(self._held)
        if self._held:
            _, self._theta, self._P, self.J, self.secants = self._held[0]
            self._held.clear()
            self.undone += 1
        self._phi, self._ds, self._frames = None, np.zeros(2), 0
        return n

    def _learn(self, phi_sum: np.ndarray, ds_sum: np.ndarray) -> None:
        """One finished secant: regressor ``phi_sum``, measured motion ``ds_sum`` (px)."""
        total = self._theta @ phi_sum
        n = self.J.shape[1]
        w = np.ones(n) if self.weights is None else np.asarray(self.weights, float)
        dw = phi_sum / np.tile(w, 3)
        nq = float(phi_sum @ dw)
        unlike = self._moved_unlike(ds_sum, total)
        if nq <= 0 or unlike == "far":
            return
        if unlike == "ratio":
            self.refused += 1
            return
        if self.kalman:
            self._kalman_update(phi_sum, ds_sum - total)
        else:
            self._theta = self._theta + self.gain * np.outer(ds_sum - total, dw) / nq
        self.J = self._theta[:, :n].copy()

    def _drift(self, phi: np.ndarray) -> np.ndarray:
        """The process noise (variance per entry of [J0 Jx Jy]) over the travel ``phi`` predicts."""
        n = len(self._scale2)
        travel = float(np.hypot(*(self._theta @ phi)))
        q = np.tile(self._scale2, 3) * (self.drift_rel ** 2) * travel / 100.0
        if not self.spatial:
            q[n:] = 0
        return q

    def _kalman_update(self, phi: np.ndarray, err_px: np.ndarray) -> None:
        """One secant as a Kalman measurement of [J0 Jx Jy] (both rows share the regressor, so
        one covariance serves both). The prior and the drift are relative to each column's own
        norm at identification, so nothing carries an actuator's units: an actuator whose column
        is uncertain learns fast, one that is known and barely used stays."""
        n = len(self._scale2)
        if self._P is None:
            self._P = np.diag(np.tile(self._scale2, 3) * np.repeat([self.prior_rel ** 2] + [self.spatial_rel ** 2] * 2, n))
            if not self.spatial:
                self._P[n:, :] = 0
                self._P[:, n:] = 0
        P = self._P + np.diag(self._drift(phi))
        Pphi = P @ phi
        s = float(phi @ Pphi) + self.secant_noise_px ** 2
        if self.gate_sigmas is not None and float(err_px @ err_px) > 2.0 * self.gate_sigmas ** 2 * s:
            self.refused += 1
            self._P = P
            return
        self.secants += 1
        k = Pphi / s
        self._theta = self._theta + np.outer(err_px, k)
        self._P = P - np.outer(k, Pphi)
        self._P = 0.5 * (self._P + self._P.T)


#: Scale and rotation, as directions in the space of a 2x2 matrix's entries (c11, c12, c21, c22):
#: a dC = a I + b [[0, -1], [1, 0]].
_SCALE = np.array([1.0, 0.0, 0.0, 1.0])
_ROTATION = np.array([0.0, -1.0, 1.0, 0.0])


@dataclass
class ImageCorrection(Broyden):
    """A given Jacobian's 2x2 image-side correction C (the Jacobian used is C times the one given),
    learnt from the same secants as :class:`Broyden` (``observe`` is given the motion the given
    Jacobian predicts, px, and the one measured), by a Kalman filter on C's four entries.

    A calibration's error is mostly a rotation (hand-eye) and a scale (mm per px, a lens): the prior
    couples the entries as those do (``prior_rel`` on each), and leaves the rest (a shear, a scale
    along one axis) ``general_rel``. So motion in one direction tells the correction for both, as
    far as the error is a rotation and a scale: a correction that learnt only the direction seen
    steered a 30 degrees error on the other one as given until the path turned (RESULTS.md, closed
    loop, 2026-12-25 (evening, 2)). The drift (``drift_rel`` per 100 px of travel) is per entry.
    """

    general_rel: float = 0.1

    def __post_init__(self):
        if np.shape(self.J) != (2, 2):
            from ..errors import InputError

            raise InputError(f"an image-side correction is a 2x2 matrix, got shape {np.shape(self.J)}: "
                             "start it at the identity, np.eye(2)")
        self.spatial, self.kalman = False, True
        super().__post_init__()

    def _prior(self) -> np.ndarray:
        return (self.prior_rel ** 2 * (np.outer(_SCALE, _SCALE) + np.outer(_ROTATION, _ROTATION))
                + self.general_rel ** 2 * np.eye(4))

    def _innovation(self, phi: np.ndarray, ds_px: np.ndarray):
        """(error px, its covariance px^2, H, P with the drift) of a secant whose regressor is ``phi``."""
        p = phi[:2]
        H = np.array([[p[0], p[1], 0.0, 0.0], [0.0, 0.0, p[0], p[1]]])
        P = (self._prior() if self._P is None else self._P)
        P = P + np.eye(4) * self.drift_rel ** 2 * float(np.hypot(*(self.J @ p))) / 100.0
        S = H @ P @ H.T + np.eye(2) * self.secant_noise_px ** 2
        return ds_px - self.J @ p, S, H, P

    def _gated(self, err: np.ndarray, S: np.ndarray) -> bool:
        return self.gate_sigmas is not None and float(err @ np.linalg.solve(S, err)) > 2.0 * self.gate_sigmas ** 2

    def _gate_refuses(self, phi_sum: np.ndarray, ds_sum: np.ndarray) -> bool:
        err, S, _, _ = self._innovation(phi_sum, ds_sum)
        return self._gated(err, S)

    def _kalman_update(self, phi: np.ndarray, err_px: np.ndarray) -> None:
        err, S, H, P = self._innovation(phi, self.J @ phi[:2] + err_px)
        if self._gated(err, S):
            self.refused += 1
            self._P = P
            return
        self.secants += 1
        K = P @ H.T @ np.linalg.inv(S)
        C = self.J + (K @ err).reshape(2, 2)
        self._theta = self._theta.copy()
        self._theta[:, :2] = C
        P = (np.eye(4) - K @ H) @ P
        self._P = 0.5 * (P + P.T)

    def distance(self, C: np.ndarray) -> float:
        """Mahalanobis distance squared of ``C`` from the identity, in the estimate's uncertainty."""
        d = (np.asarray(C, float) - np.eye(2)).ravel()
        P = self._prior() if self._P is None else self._P
        return float(d @ np.linalg.solve(P, d))

    @staticmethod
    def spread(P: np.ndarray | None) -> float:
        """The largest standard deviation of an entry's combination under ``P`` (inf: none yet)."""
        return float("inf") if P is None else float(np.sqrt(np.linalg.eigvalsh(P).max()))
