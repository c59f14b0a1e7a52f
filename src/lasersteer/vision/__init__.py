"""Vision: residue detection (learned, or the classic rules), the laser spot, and tracking (paper §II-A)."""

from .detect import (DetectorConfig, SpotMeasurement, beam_blind, detect_spot, find_moved_spot, find_spot, glint_mask,
                     region_mask)
from .residues import METHODS, Candidate, Detection, detect, detect_regions
from .track import SpotTracker, TrackedRegion, Tracker, TrackState

__all__ = ["DetectorConfig", "SpotMeasurement", "detect_regions", "detect", "Detection", "Candidate", "METHODS",
           "detect_spot", "find_spot", "find_moved_spot", "beam_blind", "glint_mask", "region_mask", "TrackedRegion",
           "Tracker", "TrackState", "SpotTracker"]
