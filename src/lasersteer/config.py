"""One configuration file for every command: ``--config lasersteer.toml``.

Five sections, each the fields of one frozen dataclass: ``[detector]``
(:class:`lasersteer.vision.DetectorConfig`), ``[planner]`` (:class:`PlannerConfig`),
``[control]`` (:class:`lasersteer.control.ControlConfig`), ``[gate]``
(:class:`lasersteer.control.GateConfig`) and ``[monitor]``
(:class:`lasersteer.control.MonitorConfig`). A key the dataclass does not have is an
error that names it; a value of the wrong type too. ``lasersteer config --dump``
prints every default with its unit and why it is what it is.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import InputError

__all__ = ["PlannerConfig", "Settings", "load_settings", "dump_settings", "settings_dict", "FIELD_DOCS"]


@dataclass(frozen=True)
class PlannerConfig:
    """How regions become a laser path (see :func:`lasersteer.pipeline.plan_scan`)."""

    spot_diameter_px: float = 5.0
    mm_per_px: float = 0.12
    pattern: str = "contour"
    order: str = "auto"
    overlap: float = 0.25
    edge_offset_px: float = 0.25
    small_regions: str = "error"
    dose_plan: bool = True
    spot_profile: str = "top-hat"

    def plan_kwargs(self) -> dict:
        """The keyword arguments of :func:`lasersteer.pipeline.plan_scan`."""
        return dataclasses.asdict(self)


def _sections():
    from .control.gate import GateConfig
    from .control.monitor import MonitorConfig
    from .control.steering import ControlConfig
    from .vision.detect import DetectorConfig

    return {"detector": DetectorConfig, "planner": PlannerConfig, "control": ControlConfig, "gate": GateConfig,
            "monitor": MonitorConfig}


@dataclass(frozen=True)
class Settings:
    """Every section's settings, and the file they came from (None: the defaults)."""

    detector: Any = None
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    control: Any = None
    gate: Any = None
    monitor: Any = None
    source: str | None = None

    def __post_init__(self):
        for name, cls in _sections().items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, cls())


def _coerce(value, tp, where: str):
    """``value`` as the field type ``tp`` (TOML has no tuples and writes ints for whole floats)."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if value is None and type(None) in args:
            return None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, where)
            except InputError:
                continue
        raise InputError(f"{where} must be {' or '.join(getattr(a, '__name__', str(a)) for a in args)}, got {value!r}")
    if origin is tuple:
        if not isinstance(value, list):
            raise InputError(f"{where} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], where) for v in value)
        if len(value) != len(args):
            raise InputError(f"{where} must have {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, where) for v, a in zip(value, args))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{where} must be a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{where} must be a whole number, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise InputError(f"{where} must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise InputError(f"{where} must be a string, got {value!r}")
        return value
    return value


def _build(cls, values: dict, section: str):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in values.items():
        if key not in names:
            raise InputError(f"unknown key '{key}' in [{section}] of the configuration; "
                             f"'lasersteer config --dump' lists the keys")
        kwargs[key] = _coerce(value, hints[key], f"[{section}] {key}")
    return cls(**kwargs)


def load_settings(path: str | Path | None) -> Settings:
    """Settings from a TOML file (None: the defaults). Errors name the file, section and key."""
    if path is None:
        return Settings()
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise InputError(f"configuration file not found: {p}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read configuration file {p}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"configuration file {p} is not valid TOML: {exc}") from None
    sections = _sections()
    built = {}
    for name, values in data.items():
        if name not in sections:
            raise InputError(f"unknown section [{name}] in {p}; sections: {', '.join(sections)}")
        if not isinstance(values, dict):
            raise InputError(f"[{name}] in {p} must be a table of keys")
        built[name] = _build(sections[name], values, name)
    return Settings(**built, source=str(p))


def settings_dict(settings: Settings) -> dict:
    """The settings as plain data (for metrics.json)."""
    out = {"source": settings.source}
    for name in _sections():
        out[name] = _plain(dataclasses.asdict(getattr(settings, name)))
    return out


def _plain(v):
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    return v


def _toml_value(v) -> str:
    if v is None:
        return None
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace('"', '\\"') + '"'
    if isinstance(v, float):
        return repr(v) if v == v and abs(v) != float("inf") else ("inf" if v > 0 else "-inf")
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return str(v)


def dump_settings(settings: Settings | None = None) -> str:
    """TOML of every setting with its unit and a one-line reason (``lasersteer config --dump``)."""
    settings = settings or Settings()
    lines = ["# lasersteer configuration: every key, its default, unit and why.",
             "# Keys left out keep their defaults; unknown keys are an error.", ""]
    for name, cls in _sections().items():
        lines.append(f"[{name}]")
        for f in dataclasses.fields(cls):
            value = getattr(getattr(settings, name), f.name)
            unit, why = FIELD_DOCS.get((name, f.name), ("", ""))
            text = _toml_value(value)
            comment = f"  # {unit}; {why}" if unit else f"  # {why}"
            if text is None:
                lines.append(f"# {f.name} =  (unset){comment}")
            else:
                lines.append(f"{f.name} = {text}{comment}")
        lines.append("")
    return "\n".join(lines)


#: (unit, one-line reason) of every setting; tests keep it complete.
FIELD_DOCS: dict[tuple[str, str], tuple[str, str]] = {
    # detector
    ("detector", "method"): ("", "'learned': per-pixel model + U-Net veto; 'cnn': the U-Net alone; 'classic': the hand-set rules"),
    ("detector", "residue_threshold"): ("probability", "a pixel is residue above an even chance"),
    ("detector", "min_confidence"): ("0-1", "candidates scoring less are dropped (review picture shows them)"),
    ("detector", "cnn_veto"): ("probability", "a candidate the U-Net gives less mean residue probability is dropped (0: off)"),
    ("detector", "sure_score"): ("0-1", "a candidate scoring this is kept though mostly saturated or partly on an instrument"),
    ("detector", "work_area_px"): ("px (area, [smallest, largest])", "frames outside this area range are resampled for detection (unset: the model's training sizes)"),
    ("detector", "instrument_threshold"): ("probability", "a pixel is instrument or tube above an even chance"),
    ("detector", "min_instrument_area_px"): ("px", "smaller instrument blobs are noise, not keep-out"),
    ("detector", "instrument_grow_px"): ("px", "margin added round instruments before the spot's own d/2"),
    ("detector", "refine_edges"): ("", "learned outlines move to the half-contrast edge (the map is half size)"),
    ("detector", "smooth_sigma_px"): ("px", "classic: averages out a residue's granular texture"),
    ("detector", "seed_margin"): ("whiteness", "classic: seeds clear the tissue median by this"),
    ("detector", "seed_mad_k"): ("MADs", "classic: or by this many robust deviations"),
    ("detector", "grow_margin"): ("whiteness", "classic: hysteresis growth threshold"),
    ("detector", "grow_mad_k"): ("MADs", "classic: growth in robust deviations"),
    ("detector", "min_brightness"): ("x frame median", "classic: no residue in shadow"),
    ("detector", "dark_level"): ("0-1", "darker pixels are outside the lit view or in a recess"),
    ("detector", "glint_min_channel"): ("0-1", "all channels above this: a specular glint"),
    ("detector", "glint_margin_px"): ("px", "classic: glints' halo excluded too"),
    ("detector", "min_area_px"): ("px", "smaller candidates cannot be told from noise"),
    ("detector", "max_glint_share"): ("share", "a candidate mostly glint is a glint"),
    ("detector", "min_seed_share"): ("share", "classic: a component must be seeded"),
    ("detector", "ring_px"): ("px", "the tissue ring a candidate is compared with"),
    ("detector", "min_thickness_px"): ("px", "inscribed radius: slivers are not residues"),
    ("detector", "max_elongation"): ("ratio", "area over the largest inscribed disc: cords and rims are long"),
    ("detector", "edge_band_px"): ("px", "classic: the outline is re-decided within this band"),
    ("detector", "edge_sigma_px"): ("px", "classic: smoothing for the outline's half-contrast"),
    ("detector", "min_ring_whiteness"): ("whiteness", "classic: a residue is whiter than its ring"),
    ("detector", "min_ring_brightness"): ("ratio", "classic: and not darker"),
    ("detector", "spot_min_score"): ("contrast", "no spot below this: never a guess"),
    ("detector", "spot_search_radius_px"): ("px", "the spot moves at most this between frames"),
    ("detector", "spot_colour"): ("", "the aiming beam's colour: green, red, blue, or auto (found at the first clear spot)"),
    ("detector", "spot_centre"): ("", "a tracked spot's centre: added light (fitted to what it adds to the remembered tissue), or colour"),
    # planner
    ("planner", "spot_diameter_px"): ("px", "the laser spot's diameter d on the tissue"),
    ("planner", "mm_per_px"): ("mm/px", "the scale on the tissue (the paper's 0.12)"),
    ("planner", "pattern"): ("", "contour: rings without sharp turns suit a wire-driven tool"),
    ("planner", "order"): ("", "auto: exact for few regions, heuristic for many"),
    ("planner", "overlap"): ("share of d", "neighbouring passes overlap: room for tracking error"),
    ("planner", "edge_offset_px"): ("px", "clinical margin: how far the spot's rim may reach past the edge"),
    ("planner", "small_regions"): ("", "regions under the spot: error, skip or treat (one shot)"),
    ("planner", "dose_plan"): ("", "plan the laser's power along each scan for an even dose (off: full power)"),
    ("planner", "spot_profile"): ("", "the spot's profile the dose is planned for: top-hat or gaussian"),
    # gate
    ("gate", "margin_px"): ("px", "the region less this is where the spot centre may burn"),
    ("gate", "max_error_px"): ("px", "the spot must be this close to the path"),
    ("gate", "min_spot_z"): ("robust sigmas", "the spot must stand this far above its own frame's noise"),
    ("gate", "max_step_px"): ("px", "a larger unexplained jump is not trusted"),
    ("gate", "prediction_sigmas"): ("", "the predicted spot must be this many recent prediction errors inside"),
    ("gate", "jump_hold_s"): ("s", "after a jump the surgical laser waits this long for the spot to move as commanded"),
    ("gate", "ellipse_inset"): ("", "the predicted spot's error ellipse must lie inside along both axes, not only towards the nearest edge"),
    # monitor
    ("monitor", "stale_frames"): ("frames", "older than the usual latency by this: stale"),
    ("monitor", "min_contrast_share"): ("share", "below this share of the first frame's contrast: smoke"),
    ("monitor", "max_saturated_gain"): ("share", "this much more saturated view: glare"),
    ("monitor", "tissue_motion_px"): ("px", "the tissue's shift changing this much: it moves"),
    ("monitor", "motion_window_s"): ("s", "over this window"),
    ("monitor", "tissue_sigmas"): ("", "or by this many times the shift's own RMS change over still windows"),
    ("monitor", "tissue_motion_max_px"): ("px", "that noise term at most this (a real motion is always seen)"),
    ("monitor", "shift_noise_s"): ("s", "time constant of the shift's noise estimate"),
    ("monitor", "steady_s"): ("s", "still this long: re-plan"),
    ("monitor", "replan_px"): ("px", "re-plan when the tissue moved more than this"),
    ("monitor", "actuation_window_s"): ("s", "the spot must follow the commands over this window"),
    ("monitor", "actuation_min_px"): ("px", "windows with less expected motion are not judged"),
    ("monitor", "actuation_tolerance"): ("share", "of the expected motion"),
    ("monitor", "actuation_floor_px"): ("px", "plus at least this"),
    ("monitor", "actuation_sigmas"): ("innovations", "or this many of the estimate's own errors"),
    ("monitor", "push_window_s"): ("s", "and over this longer window, commands that push the spot one way"),
    ("monitor", "push_min_px"): ("px", "by more than this"),
    ("monitor", "push_progress"): ("share", "must take it at least this share of the way (a stall just short of the reference)"),
    ("monitor", "push_one_way"): ("share", "one way: their sum at least this share of their steps' lengths"),
    ("monitor", "jump_px"): ("px", "a frame's unexplained motion beyond this is a jump"),
    ("monitor", "jump_sigmas"): ("innovations", "or beyond this many of the estimate's own errors"),
    ("monitor", "jump_share"): ("share", "plus this share of the expected step"),
    ("monitor", "hold_s"): ("s", "a fault stays this long after its last evidence"),
    ("monitor", "spot_hidden_s"): ("s", "a glint may hide the spot this long before it is lost"),
    ("monitor", "lost_stop_s"): ("s", "spot lost this long: stop"),
    ("monitor", "actuation_stop_s"): ("s", "actuators unresponsive this long: stop"),
    ("monitor", "pause_stop_s"): ("s", "paused this long: stop"),
    ("monitor", "region_wait_s"): ("s", "a region's tracker lost this long: skip it, reported"),
    ("monitor", "prediction_tail_s"): ("s", "how long the gate's prediction errors beyond its scale (slips) bound the next prediction"),
    # control
    ("control", "controller"): ("", "follow: path following; paper: the paper's waypoint law"),
    ("control", "paper_gain"): ("1/s", "the paper's lambda"),
    ("control", "paper_period_s"): ("s", "the paper's 100 ms iteration"),
    ("control", "paper_arrival_px"): ("px", "the paper's 1 px waypoint threshold"),
    ("control", "paper_waypoint_px"): ("px", "waypoint spacing along scans"),
    ("control", "scan_speed_px_s"): ("px/s", "the reference's speed with the laser on"),
    ("control", "transit_speed_px_s"): ("px/s", "its speed between regions"),
    ("control", "lateral_accel_px_s2"): ("px/s2", "slower in curves, or the spot cuts them"),
    ("control", "accel_px_s2"): ("px/s2", "speeds are reached and left gently"),
    ("control", "min_speed_px_s"): ("px/s", "never crawls: a reference at rest burns one spot"),
    ("control", "kp"): ("1/s", "feedback on the path error (tuned on family seeds 0-39)"),
    ("control", "ki"): ("1/s2", "integral feedback: friction and bias"),
    ("control", "integral_px_s"): ("px/s", "bounds the integral's pull"),
    ("control", "gain_delay_ref_s"): ("s", "loop delay the gains are for; much slower loops get less"),
    ("control", "scan_lag_px"): ("px", "full speed within the first, stop beyond the second (scans)"),
    ("control", "transit_lag_px"): ("px", "the same on transits"),
    ("control", "stall_release_s"): ("s", "held this long with the spot on the reference: go on"),
    ("control", "drive_headroom"): ("share", "ask at most this of what the drive can do"),
    ("control", "dwell_s"): ("s", "the reference waits this long on a single shot"),
    ("control", "gate_window_px"): ("px", "how far back the gate looks for the spot on the path"),
    ("control", "lost_coast_s"): ("s", "coast on the model this long when the spot is lost"),
    ("control", "lost_advance_s"): ("s", "the reference advances the first part of that (revisited later)"),
    ("control", "reidentify_px"): ("px", "a spot running this far from the path: identify again"),
    ("control", "reach_probe_s"): ("s", "an actuation fault this long is probed: out of reach, or a stall"),
    ("control", "unfollowed_spots"): ("spot diameters", "commanded this far beyond where the spot is seen to go: hold still, probe"),
    ("control", "relocate_by_motion"): ("", "a probe (or an identification pulse) the spot measured does not follow: "
                                            "take the light that moved as the drive was told for the spot; "
                                            "a spot never seen: move the drive a little to find it"),
    ("control", "confirm_sight"): ("", "a given Jacobian: the first spot seen is steered on only once the drive is "
                                       "seen to move it (or the light that moved is taken for it)"),
    ("control", "id_target_px"): ("px", "identification pulses must move the spot this far"),
    ("control", "id_pulse_s"): ("s", "identification pulses are held this long (whole frames, at least one)"),
    ("control", "broyden_gain"): ("share", "of each secant's correction"),
    ("control", "broyden_min_px"): ("px", "secants over at least this motion"),
    ("control", "spatial_jacobian"): ("", "learn how J varies across the view"),
    ("control", "jacobian_update"): ("", "kalman (weighs each secant by the estimate's uncertainty) or broyden"),
    ("control", "kalman_prior_rel"): ("share", "of each identified column's norm: its prior uncertainty"),
    ("control", "kalman_spatial_rel"): ("share", "of a column's norm: prior uncertainty of its change over 100 px"),
    ("control", "kalman_drift_rel"): ("share", "of a column's norm it may drift per 100 px of the spot's travel"),
    ("control", "kalman_noise_px"): ("px", "error of one secant's measured motion"),
    ("control", "refine_jacobian"): ("", "a given Jacobian: learn online a 2x2 image-side correction of it (a "
                                         "calibration's rotation or scale) from the motion the spot shows (off: "
                                         "used as given)"),
    ("control", "refine_prior_rel"): ("share", "the correction's prior uncertainty as a rotation and a scale"),
    ("control", "refine_general_rel"): ("share", "the correction's prior uncertainty otherwise (shear, one axis)"),
    ("control", "refine_drift_rel"): ("share", "how much the correction may change per 100 px of the spot's travel"),
    ("control", "refine_defer_s"): ("s", "what the correction learnt stays provisional this long: undone on a fault "
                                         "that puts the image in doubt (0: kept at once)"),
    ("control", "backlash"): ("actuator units", "calibrated play; unset: measured"),
    ("control", "stiction"): ("actuator units/s", "calibrated friction; unset: measured"),
    ("control", "backlash_share"): ("share", "of a calibrated play taken up"),
    ("control", "identified_backlash_share"): ("share", "of a measured play taken up"),
    ("control", "adapt_friction"): ("", "refine friction online (off: it drifted on redundant drives)"),
    ("control", "latency_frames"): ("frames", "the camera's latency when known; unset: measured (a given "
                                               "Jacobian: checked against the image)"),
    ("control", "lag_s"): ("s", "the drive's lag when known; unset: measured"),
    ("control", "track_every_frames"): ("frames", "one region's CSRT update every this many frames"),
    ("control", "shift_every_frames"): ("frames", "the tissue's shift every this many frames"),
    ("control", "recheck_every_s"): ("s", "look for residues again this often (0: only when a region is lost); "
                                          "those not in the plan are reported"),
    ("control", "max_delay_s"): ("s", "the longest loop delay (camera plus drive) measured; a slower loop fails"),
    ("control", "period_tolerance"): ("share of dt", "a stamped frame this far off one period teaches nothing"),
    ("control", "missed_period_drive"): ("", "'hold': the drive runs the last command on in a missed period; 'zero': it stops"),
    ("control", "dose_control"): ("", "the surgical laser's power share follows the spot's speed (off: full power)"),
    ("control", "directional_inset"): ("", "the gate's prediction inset uses the error across the edge, not its magnitude"),
    ("control", "prediction_min_samples"): ("frames", "checked predictions before the gate uses their measured error"),
    ("control", "prediction_tail"): ("", "the predicted points moved by any recent slip (an error the scale left out) must stay allowed"),
    ("control", "late_answer_bound"): ("", "and where the spot ends if this frame's command reaches the drive late (it runs the one before again), "
                                           "or is if an unseen frame's did (once an untold one was seen)"),
    ("control", "faint_far_is_no_spot"): ("", "a spot fainter than the gate trusts, farther from where the commands put it than a jump allows, is none"),
    ("control", "play_either_side"): ("", "and where the spot ends if the drive's play is on the other side from the model's belief"),
    ("control", "max_blind_share"): ("share of a region", "a region the camera hides the aiming beam on (its channel near "
                                     "clipping) on more than this is treated on its seeable part only, the rest reported "
                                     "(none seeable: left out; 1: never)"),
    ("control", "region_lost_s"): ("s", "the spot lost this long in all within one region: the rest of it is left "
                                   "and reported (0: never)"),
    ("control", "min_headroom"): ("share of full scale", "the beam's channel this far below clipping at least, or the aiming "
                                  "spot cannot be seen there"),
}
