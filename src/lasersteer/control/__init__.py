"""Control: image-based visual servoing of the laser spot and the laser gate (paper §III).

One concept per module: :mod:`.steering` (the :class:`LaserSteering` facade), :mod:`.task`
(the servo task and its pseudo-inverse), :mod:`.reference` (timing along the path),
:mod:`.jacobian` (identification and Broyden), :mod:`.drive` (delay, lag, friction, play:
prediction and compensation), :mod:`.monitor` (fault evidence), :mod:`.supervisor` (phases, stops,
the report), :mod:`.perception` (what is seen), :mod:`.gate` (the laser).
"""

from .gate import LASER_STATES, GateConfig, LaserGate
from .monitor import FAULT_NAMES, FaultMonitor, MonitorConfig
from .steering import CONTROLLERS, DEFAULT_MAX_RATE, Command, ControlConfig, LaserSteering
from .task import ServoTask, weighted_pinv

__all__ = ["LASER_STATES", "GateConfig", "LaserGate", "CONTROLLERS", "Command", "ControlConfig", "LaserSteering",
           "DEFAULT_MAX_RATE", "FAULT_NAMES", "FaultMonitor", "MonitorConfig", "ServoTask", "weighted_pinv"]
