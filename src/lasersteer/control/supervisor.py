"""The supervisor: the procedure's phases, its faults over time, and what happened.

It owns the clock (seconds), the events (faults raised and cleared, re-plans,
skipped regions, re-identifications, stops), the counters that turn a fault
that lasts into a stop, and the report a surgeon reads afterwards: completed or
why not, which regions or stretches were left untreated, and every event with
its time.
"""

from __future__ import annotations

from dataclasses import dataclass, field

__all__ = ["Supervisor", "PHASES"]

#: What a :class:`lasersteer.control.Command` can say the procedure is doing.
PHASES = ("identify", "transit", "scan", "lost", "paused", "probe", "done", "stopped")


@dataclass
class Supervisor:
    """Clock, events, fault timers and the stop decision.

    t_s: the procedure's time (the capture stamp of the frame being answered, when known).
    """

    t_s: float = 0.0
    events: list[dict] = field(default_factory=list)
    stop_reason: str | None = None
    skipped: dict[int, str] = field(default_factory=dict)
    #: Regions planned on a part of them only: what was left out, and why.
    parts: dict[int, str] = field(default_factory=dict)
    untreated_stretches: list[dict] = field(default_factory=list)
    _since: dict[str, float] = field(default_factory=dict)
    _faults_before: frozenset = frozenset()

    def event(self, kind: str, detail: str) -> None:
        """Record an event at the current time."""
        self.events.append({"t_s": round(self.t_s, 4), "event": kind, "detail": detail})

    def stop(self, reason: str) -> None:
        """Stop the procedure for ``reason`` (once)."""
        if self.stop_reason is None:
            self.stop_reason = reason
            self.event("stop", reason)

    def timer(self, name: str, running: bool, dt_s: float) -> float:
        """Seconds that condition ``name`` has held without a break (0 when it does not hold now)."""
        if not running:
            self._since.pop(name, None)
            return 0.0
        self._since[name] = self._since.get(name, 0.0) + dt_s
        return self._since[name]

    def elapsed(self, name: str) -> float:
        """Seconds condition ``name`` has held so far: :meth:`timer`'s count, left as it is (0 when
        it does not hold)."""
        return self._since.get(name, 0.0)

    def faults(self, active: frozenset[str]) -> None:
        """The monitor's active faults this frame: onsets and clearances become events."""
        for f in sorted(active - self._faults_before):
            self.event("fault", f)
        for f in sorted(self._faults_before - active):
            self.event("cleared", f)
        self._faults_before = frozenset(active)

    def skip(self, region: int, reason: str) -> None:
        """Region ``region`` is left untreated, for ``reason``."""
        if region not in self.skipped:
            self.skipped[region] = reason
            self.event("skip-region", f"region {region}: {reason}; left untreated")

    def part(self, region: int, reason: str) -> None:
        """Only part of region ``region`` is to be treated; the rest is left untreated, for ``reason``."""
        self.parts[region] = f"{self.parts[region]}; {reason}" if region in self.parts else reason
        self.event("part-region", f"region {region}: {reason}")

    def untreated(self, region: int | None, from_px: float, to_px: float, reason: str) -> None:
        """A stretch of a scan (arc length from/to along the path) was not treated."""
        self.untreated_stretches.append({"region": region, "from_px": round(from_px, 2), "to_px": round(to_px, 2),
                                         "length_px": round(to_px - from_px, 2), "reason": reason})
        self.event("untreated-stretch", f"region {region}: {to_px - from_px:.1f} px of scan not treated ({reason})")
