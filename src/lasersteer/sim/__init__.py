"""The simulator: a synthetic endoscope, drives (the Panda + flexible tool and a family of others),
fault scenarios and the closed loop that scores a whole procedure.

Everything here exists to develop and measure the steering; a lab's own camera and robot take
its place. The Panda's kinematics need the ``sim`` extra (roboticstoolbox-python).
"""

from .endoscope import CAMERA_SIZE_WH, EndoscopeScene, Frame, make_scene
from .faults import FAULT_KINDS, Fault, FaultInjector, default_fault
from .family import (FAMILY_REPORT_SEEDS, FAMILY_TUNE_SEEDS, Drive, DriveConfig, LinearDrive, PandaDrive, make_drive,
                     sample_drive)
from .loop import RunResult, SimConfig, simulate
from .plant import Plant, PlantConfig

__all__ = ["CAMERA_SIZE_WH", "EndoscopeScene", "Frame", "make_scene", "FAULT_KINDS", "Fault", "FaultInjector",
           "default_fault", "FAMILY_REPORT_SEEDS", "FAMILY_TUNE_SEEDS", "Drive", "DriveConfig", "LinearDrive",
           "PandaDrive", "make_drive", "sample_drive", "RunResult", "SimConfig", "simulate", "Plant", "PlantConfig"]
