"""lasersteer: automatic laser steering for middle ear surgery.

Pipeline (one sub-package per stage): ``planning`` (regions, coverage
patterns, ordering), ``vision`` (detection, tracking), ``control`` (visual
servoing, laser gating), ``sim`` (scene, camera, robot, plant, closed loop);
``pipeline`` joins vision and planning. Image coordinates are (x, y) pixels,
x right, y down.

The names below load on first use, so that ``import lasersteer`` costs next
to nothing and a robot PC that only steers never imports the simulator.
"""

from __future__ import annotations

import importlib

from ._version import __version__
from .errors import (ImageError, InputError, LaserSteerError, MaskError, NotAvailableError, OrderingError,
                     OutputError, PlanFormatError, PlanningError, ProcedureIncomplete)

_LAZY = {
    "CoverageStats": "metrics", "coverage_stats": "metrics", "DoseStats": "metrics",
    "ORDER_METHODS": "planning.ordering", "OrderResult": "planning.ordering", "solve_order": "planning.ordering",
    "PATTERNS": "planning.patterns", "scan_region": "planning.patterns",
    "SCHEMA": "planning.plan", "Plan": "planning.plan", "Segment": "planning.plan",
    "plan_from_regions": "planning.plan", "plan_power": "planning.dose",
    "plan_scan": "pipeline", "check_plan": "pipeline",
    "Region": "regions", "region_from_contour": "regions", "regions_from_labels": "regions",
    "Tracker": "vision", "TrackState": "vision", "SpotTracker": "vision", "detect_regions": "vision",
    "detect_spot": "vision",
    "Command": "control", "ControlConfig": "control", "GateConfig": "control", "LaserGate": "control",
    "LaserSteering": "control", "MonitorConfig": "control",
}

__all__ = ["__version__", "LaserSteerError", "InputError", "ImageError", "MaskError", "PlanFormatError",
           "PlanningError", "OrderingError", "NotAvailableError", "OutputError", "ProcedureIncomplete", *_LAZY]


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'lasersteer' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(__all__)
