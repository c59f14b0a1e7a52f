"""Control: image-based visual servoing of the laser spot and the laser gate (paper §III)."""

from .gate import LASER_STATES, GateConfig, LaserGate
from .monitor import FAULT_NAMES, FaultMonitor, MonitorConfig
from .servo import CONTROLLERS, Command, ControlConfig, LaserSteering

__all__ = ["LASER_STATES", "GateConfig", "LaserGate", "CONTROLLERS", "Command", "ControlConfig", "LaserSteering",
           "FAULT_NAMES", "FaultMonitor", "MonitorConfig"]
