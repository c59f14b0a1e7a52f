"""lasersteer: automatic laser steering for middle ear surgery.

Pipeline (one sub-package per stage): ``planning`` (regions, coverage
patterns, ordering), ``vision`` (detection, tracking), ``control`` (visual
servoing, laser gating), ``sim`` (scene, camera, robot, plant, closed loop).
Image coordinates are (x, y) pixels, x right, y down.
"""

from .errors import (ImageError, InputError, LaserSteerError, MaskError, NotAvailableError, OrderingError,
                     OutputError, PlanFormatError, PlanningError)
from .metrics import CoverageStats, coverage_stats
from .planning.ordering import ORDER_METHODS, OrderResult, solve_order
from .planning.patterns import PATTERNS, scan_region
from .planning.plan import SCHEMA, Plan, Segment, plan_from_regions
from .pipeline import plan_scan
from .planning.regions import Region, region_from_contour, regions_from_labels
from .vision import Tracker, TrackState, detect_regions, detect_spot
from .control import Command, ControlConfig, GateConfig, LaserGate, LaserSteering, MonitorConfig

from ._version import __version__

__all__ = [
    "LaserSteerError", "InputError", "ImageError", "MaskError", "PlanFormatError", "PlanningError",
    "OrderingError", "NotAvailableError", "OutputError",
    "Region", "regions_from_labels", "region_from_contour",
    "PATTERNS", "scan_region", "ORDER_METHODS", "OrderResult", "solve_order",
    "Plan", "Segment", "SCHEMA", "plan_scan", "plan_from_regions",
    "CoverageStats", "coverage_stats",
    "detect_regions", "detect_spot", "Tracker", "TrackState",
    "LaserSteering", "Command", "ControlConfig", "LaserGate", "GateConfig", "MonitorConfig",
]
