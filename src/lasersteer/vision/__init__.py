"""Vision: detection of residues and of the laser spot, and their tracking (paper §II-A)."""

from .detect import DetectorConfig, SpotMeasurement, detect_regions, detect_spot, find_spot, glint_mask, region_mask
from .track import TrackedRegion, Tracker, TrackState

__all__ = ["DetectorConfig", "SpotMeasurement", "detect_regions", "detect_spot", "find_spot", "glint_mask",
           "region_mask", "TrackedRegion", "Tracker", "TrackState"]
