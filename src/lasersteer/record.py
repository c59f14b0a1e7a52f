"""MCAP recordings of a procedure (the ``record`` extra: ``mcap`` and ``mcap-ros2-support``).

One file per run, ROS 2 messages (CDR) with their schemas, so that Foxglove
opens it as it is and ``lasersteer replay`` re-scores it. No ROS installation is
needed to write or read one. Topics:

=============================  ==========================  ==========================================
topic                          type                        what
=============================  ==========================  ==========================================
/camera/image_raw/compressed   sensor_msgs/CompressedImage  the frames (JPEG), stamped at capture
/lasersteer/joint_velocity     std_msgs/Float64MultiArray   the actuator velocities commanded
/lasersteer/laser              std_msgs/String              off | aim | surgical
/lasersteer/laser_power        std_msgs/Float64             the surgical laser's power share, 0-1
/lasersteer/spot               geometry_msgs/PointStamped   the measured spot (px; z = 0)
/lasersteer/desired            geometry_msgs/PointStamped   the reference on the path (px)
/lasersteer/path               geometry_msgs/PoseArray      the desired path (px), once
/lasersteer/events             std_msgs/String              faults, re-plans, skips, stops (JSON)
/lasersteer/trajectory         std_msgs/String              the per-frame row (JSON, TRAJECTORY_COLUMNS)
/lasersteer/plan               std_msgs/String              the plan (lasersteer.plan/1 JSON), once
/lasersteer/run                std_msgs/String              what scoring needs: dt, spot, scale, version
/lasersteer/truth              sensor_msgs/Image            the scene's true residue labels (mono8), once
=============================  ==========================  ==========================================
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from .errors import InputError, NotAvailableError

__all__ = ["Recorder", "read_recording", "Recording", "TOPICS", "replay"]

_HEADER = """std_msgs/Header header
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec"""

SCHEMAS = {
    "std_msgs/String": "string data",
    "std_msgs/Float64": "float64 data",
    "std_msgs/Float64MultiArray": """std_msgs/MultiArrayLayout layout
float64[] data
================================================================================
MSG: std_msgs/MultiArrayLayout
std_msgs/MultiArrayDimension[] dim
uint32 data_offset
================================================================================
MSG: std_msgs/MultiArrayDimension
string label
uint32 size
uint32 stride""",
    "sensor_msgs/CompressedImage": _HEADER.replace("std_msgs/Header header", "std_msgs/Header header\nstring format\n"
                                                   "uint8[] data", 1),
    "sensor_msgs/Image": _HEADER.replace("std_msgs/Header header", "std_msgs/Header header\nuint32 height\n"
                                         "uint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\n"
                                         "uint8[] data", 1),
    "geometry_msgs/PointStamped": _HEADER.replace("std_msgs/Header header", "std_msgs/Header header\n"
                                                  "geometry_msgs/Point point", 1)
    + "\n================================================================================\nMSG: geometry_msgs/Point\n"
      "float64 x\nfloat64 y\nfloat64 z",
    "geometry_msgs/PoseArray": _HEADER.replace("std_msgs/Header header", "std_msgs/Header header\n"
                                               "geometry_msgs/Pose[] poses", 1)
    + """
================================================================================
MSG: geometry_msgs/Pose
geometry_msgs/Point position
geometry_msgs/Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w""",
}

TOPICS = {
    "frames": ("/camera/image_raw/compressed", "sensor_msgs/CompressedImage"),
    "velocity": ("/lasersteer/joint_velocity", "std_msgs/Float64MultiArray"),
    "laser": ("/lasersteer/laser", "std_msgs/String"),
    "laser_power": ("/lasersteer/laser_power", "std_msgs/Float64"),
    "spot": ("/lasersteer/spot", "geometry_msgs/PointStamped"),
    "desired": ("/lasersteer/desired", "geometry_msgs/PointStamped"),
    "path": ("/lasersteer/path", "geometry_msgs/PoseArray"),
    "events": ("/lasersteer/events", "std_msgs/String"),
    "trajectory": ("/lasersteer/trajectory", "std_msgs/String"),
    "plan": ("/lasersteer/plan", "std_msgs/String"),
    "run": ("/lasersteer/run", "std_msgs/String"),
    "truth": ("/lasersteer/truth", "sensor_msgs/Image"),
}


def _stamp(t_s: float) -> dict:
    sec = int(np.floor(t_s))
    return {"sec": sec, "nanosec": int(round((t_s - sec) * 1e9)) % 1_000_000_000}


def _ns(t_s: float) -> int:
    return max(0, int(round(t_s * 1e9)))


class Recorder:
    """Write a procedure into an MCAP file (see the module docstring). Use as a context manager.

    The file is written beside its target and renamed into place when closed without error.
    """

    def __init__(self, path: str | Path, jpeg_quality: int = 85):
        try:
            from mcap_ros2.writer import Writer
        except ImportError as exc:
            raise NotAvailableError("recordings need the record extra: pip install 'lasersteer[record]'") from exc
        from .io import _stage

        self.path = Path(path)
        fd, self._tmp = _stage(self.path)
        self._fh = open(fd, "wb")  # noqa: SIM115 - closed in close()
        self._w = Writer(self._fh)
        self._schemas = {name: self._w.register_msgdef(name, text) for name, text in SCHEMAS.items()}
        self.quality = int(jpeg_quality)
        self._closed = False

    def _write(self, key: str, msg: dict, t_s: float) -> None:
        topic, kind = TOPICS[key]
        self._w.write_message(topic, self._schemas[kind], msg, log_time=_ns(t_s), publish_time=_ns(t_s))

    def text(self, key: str, data, t_s: float) -> None:
        """A JSON (or plain) text message on topic ``key``."""
        self._write(key, {"data": data if isinstance(data, str) else json.dumps(data)}, t_s)

    def frame(self, image: np.ndarray, t_s: float) -> None:
        """One camera frame (BGR uint8), JPEG-compressed."""
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        self._write("frames", {"header": {"stamp": _stamp(t_s), "frame_id": "camera"}, "format": "jpeg",
                               "data": buf.tobytes()}, t_s)

    def command(self, velocity, laser: str, t_s: float, power: float | None = None) -> None:
        """The actuator velocities, the laser state and (if given) its power share sent this frame."""
        self._write("velocity", {"layout": {"dim": [], "data_offset": 0}, "data": [float(v) for v in velocity]}, t_s)
        self._write("laser", {"data": laser}, t_s)
        if power is not None:
            self._write("laser_power", {"data": float(power)}, t_s)

    def point(self, key: str, xy, t_s: float) -> None:
        """A point in image pixels (the measured spot, the reference)."""
        self._write(key, {"header": {"stamp": _stamp(t_s), "frame_id": "image"},
                          "point": {"x": float(xy[0]), "y": float(xy[1]), "z": 0.0}}, t_s)

    def path_msg(self, path_px: np.ndarray, t_s: float = 0.0) -> None:
        """The desired path (px) as poses."""
        poses = [{"position": {"x": float(x), "y": float(y), "z": 0.0},
                  "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}} for x, y in np.asarray(path_px)[::2]]
        self._write("path", {"header": {"stamp": _stamp(t_s), "frame_id": "image"}, "poses": poses}, t_s)

    def labels(self, labels: np.ndarray, t_s: float = 0.0) -> None:
        """The true residue labels (mono8)."""
        lab = np.ascontiguousarray(np.asarray(labels).astype(np.uint8))
        h, w = lab.shape
        self._write("truth", {"header": {"stamp": _stamp(t_s), "frame_id": "image"}, "height": h, "width": w,
                              "encoding": "mono8", "is_bigendian": 0, "step": w, "data": lab.tobytes()}, t_s)

    def row(self, row: dict) -> None:
        """One trajectory row, and what it holds as typed messages (spot, reference, command)."""
        t = float(row["t_s"])
        self.text("trajectory", {k: row.get(k) for k in row}, t)
        if row.get("measured_x") is not None:
            self.point("spot", (row["measured_x"], row["measured_y"]), t)
        if row.get("desired_x") is not None:
            self.point("desired", (row["desired_x"], row["desired_y"]), t)

    def close(self) -> Path:
        """Finish the file and move it into place."""
        import os

        if self._closed:
            return self.path
        self._w.finish()
        self._fh.close()
        os.chmod(self._tmp, 0o644)
        os.replace(self._tmp, self.path)
        self._closed = True
        return self.path

    def abort(self) -> None:
        """Drop the file."""
        import contextlib
        import os

        if not self._closed:
            with contextlib.suppress(Exception):
                self._fh.close()
            with contextlib.suppress(OSError):
                os.unlink(self._tmp)
            self._closed = True

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class Recording:
    """What :func:`read_recording` gives back: the rows, the plan, the truth, the run's facts, frames."""

    def __init__(self, rows, plan, labels, run: dict, events: list, frames: list, frame_times: list):
        self.trajectory = rows
        self.plan = plan
        self.labels = labels
        self.run = run
        self.events = events
        self.frames = frames
        self.frame_times = frame_times


def read_recording(path: str | Path, with_frames: bool = False) -> Recording:
    """Read a recording written by :class:`Recorder` (``lasersteer replay``)."""
    try:
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory
    except ImportError as exc:
        raise NotAvailableError("recordings need the record extra: pip install 'lasersteer[record]'") from exc
    from .planning.plan import Plan

    p = Path(path)
    if not p.exists():
        raise InputError(f"recording not found: {p}")
    rows, plan, labels, run, events, frames, times = [], None, None, {}, [], [], []
    try:
        with open(p, "rb") as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            for schema, channel, message, msg in reader.iter_decoded_messages():
                topic = channel.topic
                if topic == TOPICS["trajectory"][0]:
                    rows.append(json.loads(msg.data))
                elif topic == TOPICS["plan"][0]:
                    plan = Plan.from_json(msg.data)
                elif topic == TOPICS["run"][0]:
                    run = json.loads(msg.data)
                elif topic == TOPICS["events"][0]:
                    events.append(json.loads(msg.data))
                elif topic == TOPICS["truth"][0]:
                    labels = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.width).copy()
                elif topic == TOPICS["frames"][0] and with_frames:
                    frames.append(cv2.imdecode(np.frombuffer(bytes(msg.data), np.uint8), cv2.IMREAD_COLOR))
                    times.append(message.log_time * 1e-9)
    except Exception as exc:  # noqa: BLE001 - a broken file is an input error with its cause
        raise InputError(f"{p} is not a readable lasersteer recording ({type(exc).__name__}: {exc})") from exc
    if plan is None or not rows:
        raise InputError(f"{p} holds no plan or no trajectory: not a lasersteer recording")
    rows.sort(key=lambda r: r["t_s"])
    return Recording(rows, plan, labels, run, events, frames, times)


def replay(path: str | Path):
    """Re-score a recording: a :class:`lasersteer.sim.loop.RunResult`-like object with fresh metrics."""
    from types import SimpleNamespace

    from .metrics import score_run

    rec = read_recording(path, with_frames=True)
    if rec.labels is None:
        raise InputError(f"{path} holds no truth (/lasersteer/truth): a recording of a real procedure can be "
                         "replayed for its figures, not re-scored")
    run = rec.run
    plan = rec.plan
    keep = None
    if plan.no_fire is not None:
        import shapely

        h, w = rec.labels.shape
        ys, xs = np.mgrid[0:h, 0:w]
        keep = shapely.contains_xy(plan.no_fire, xs.ravel(), ys.ravel()).reshape(h, w)
    events = [e for e in rec.events]
    report = {"completed": bool(run.get("metrics", {}).get("completed", rec.trajectory[-1].get("phase") == "done")),
              "stop_reason": run.get("metrics", {}).get("stop_reason"), "events": events,
              "untreated_regions": run.get("metrics", {}).get("untreated_regions", [])}
    metrics, dose = score_run(plan, rec.trajectory, rec.labels, spot_diameter_px=float(run["spot_diameter_px"]),
                              mm_per_px=float(run["mm_per_px"]), dt_s=float(run["dt_s"]), keep_out=keep,
                              controller=run.get("controller", "follow"), report=report,
                              power_w=float(run.get("laser_power_w", 1.0)),
                              profile=run.get("spot_profile", "top-hat"))
    metrics = {"replayed_from": str(path), "seed": run.get("seed"), "controller": run.get("controller"),
               "jacobian": run.get("jacobian"), **metrics}
    return SimpleNamespace(plan=plan, trajectory=rec.trajectory, metrics=metrics, labels=rec.labels,
                           first_frame=rec.frames[0] if rec.frames else None, frames=rec.frames or None, dose=dose)
