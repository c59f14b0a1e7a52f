"""The steering node: camera frames in, actuator velocities and the laser state out, every frame.

Topics (defaults; every name is a parameter):

* in: ``/camera/image_raw`` (``sensor_msgs/Image``, bgr8 or rgb8, sensor-data QoS), optionally
  ``/camera/camera_info``, and ``/lasersteer/interlock`` (``std_msgs/Bool``, a hardware interlock);
* out: ``/lasersteer/joint_velocity`` (``std_msgs/Float64MultiArray``), ``/lasersteer/laser``
  (``std_msgs/String``: off | aim | surgical), ``/lasersteer/laser_power`` (``std_msgs/Float64``: the
  surgical laser's power as a share of its set power, 0-1, for a laser whose power can follow the
  spot's speed; 0 unless surgical), ``/lasersteer/state`` (``std_msgs/String``, JSON:
  phase, progress, faults, the stamp answered, the command, the processing latency),
  ``/lasersteer/spot`` and ``/lasersteer/desired`` (``geometry_msgs/PointStamped``, px),
  ``/lasersteer/path`` (``geometry_msgs/PoseArray``, px, latched) and ``/lasersteer/plan``
  (``std_msgs/String``, the plan's JSON, latched).
* services ``~/start``, ``~/pause``, ``~/resume``, ``~/abort`` (``std_srvs/Trigger``).

Everything is timed from the frames' ``header.stamp``. The plan comes from ``plan`` (a plan
file) or is detected from the first frame in a worker thread; re-detections of lost regions
and rechecks run in a worker process of lower priority: every frame is answered within its
period (phase ``planning`` meanwhile; the frame the plan was made from, if it comes again, is
answered ``planned`` and the procedure starts on the next one, as ``lasersteer simulate``
starts it). No image for ``image_timeout_s``, an abort,
a stop, or shutdown: zero velocity and the laser off, at once.
"""

from __future__ import annotations

import json
import time
from collections import deque
from pathlib import Path

import numpy as np

from . import TOPICS, require_ros, use_large_frame_transport

__all__ = ["SteeringNode", "command_run", "image_to_bgr", "load_params", "DEFAULTS", "main"]

#: Parameters and their defaults (a YAML or TOML file, then ROS parameters, override them).
DEFAULTS = {
    "image_topic": TOPICS["image"], "camera_info_topic": "", "velocity_topic": TOPICS["velocity"],
    "laser_topic": TOPICS["laser"], "laser_power_topic": TOPICS["laser_power"], "state_topic": TOPICS["state"], "spot_topic": TOPICS["spot"],
    "desired_topic": TOPICS["desired"], "path_topic": TOPICS["path"], "interlock_topic": TOPICS["interlock"],
    "plan": "", "config": "", "dt": 0.04, "n_actuators": 9, "max_rate": [1.0], "weights": [1.0],
    "jacobian": [0.0], "image_timeout_s": 0.2, "autostart": True, "controller": "follow",
    "image_qos": "sensor_data",
    # 'real': the drive runs on real time, so a frame that arrives late is answered late (the
    # steering then learns nothing from that period); 'lockstep': a simulator waits for every answer.
    "drive_clock": "real",
    # The drive's command timeout, frame periods: in a period that starts with no command this
    # recent it stops (the simulator node's: 2). What a late answer leaves it running is known so.
    "drive_timeout_periods": 2.0,
    # Stamp seconds per second of this machine's clock (a simulator run faster than real time).
    "time_scale": 1.0,
}


def command_run(sent: list, deadline_ns: float, timeout_ns: float, n: int) -> np.ndarray | None:
    """What a drive ran over a period that began at ``deadline_ns`` if the newest command (the
    last of ``sent``, (wall ns, velocity) in publication order) missed it; None if it did not.

    A drive that holds its last command (a forward command controller) ran the newest one
    published before the period began, or nothing (zeros) if that one was older than its command
    timeout ``timeout_ns``.
    """
    if not sent or sent[-1][0] <= deadline_ns:
        return None
    for sent_ns, velocity in reversed(sent[:-1]):
        if sent_ns <= deadline_ns:
            return np.asarray(velocity, float) if deadline_ns - sent_ns <= timeout_ns else np.zeros(n)
    return np.zeros(n)


def load_params(path: str | Path | None) -> dict:
    """Parameters from a YAML (``lasersteer: ros__parameters: {...}`` or flat) or TOML file."""
    if not path:
        return {}
    p = Path(path)
    from ..errors import InputError

    if not p.exists():
        raise InputError(f"parameter file not found: {p}")
    text = p.read_text()
    if p.suffix in (".toml", ".tml"):
        import tomllib

        data = tomllib.loads(text)
    else:
        import yaml  # rclpy brings PyYAML

        data = yaml.safe_load(text) or {}
    if isinstance(data, dict) and len(data) == 1 and isinstance(next(iter(data.values())), dict):
        inner = next(iter(data.values()))
        data = inner.get("ros__parameters", inner)
    unknown = sorted(set(data) - set(DEFAULTS))
    if unknown:
        raise InputError(f"unknown parameter(s) {', '.join(unknown)} in {p}; known: {', '.join(DEFAULTS)}")
    return data


def image_to_bgr(msg) -> np.ndarray:
    """A ``sensor_msgs/Image`` as an (H, W, 3) BGR uint8 array (bgr8 and rgb8; others are refused)."""
    enc = msg.encoding.lower()
    if enc not in ("bgr8", "rgb8"):
        raise ValueError(f"image encoding {msg.encoding!r} is not supported; publish bgr8 or rgb8")
    buf = np.frombuffer(bytes(msg.data), np.uint8)
    if msg.step < 3 * msg.width or len(buf) < msg.step * msg.height:
        raise ValueError(f"image of {msg.width}x{msg.height} with step {msg.step} holds {len(buf)} bytes")
    img = buf[: msg.step * msg.height].reshape(msg.height, msg.step)[:, : 3 * msg.width].reshape(msg.height,
                                                                                                 msg.width, 3)
    return np.ascontiguousarray(img[..., ::-1] if enc == "rgb8" else img)


def _stamp_s(stamp) -> float:
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


class SteeringNode:
    """The node (built on rclpy when constructed); see the module docstring.

    Args:
        params: parameter overrides (a file's, or the command line's); ROS parameters override them.
    """

    def __init__(self, params: dict | None = None, node_name: str = "lasersteer"):
        require_ros()
        from concurrent.futures import ThreadPoolExecutor

        from geometry_msgs.msg import PointStamped, PoseArray
        from rclpy.node import Node
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
        from sensor_msgs.msg import CameraInfo, Image
        from std_msgs.msg import Bool, Float64, Float64MultiArray, String
        from std_srvs.srv import Trigger

        self.node = node = Node(node_name)
        values = dict(DEFAULTS)
        values.update(params or {})
        for key, value in values.items():
            node.declare_parameter(key, value)
        self.p = {k: node.get_parameter(k).value for k in DEFAULTS}
        if self.p["drive_clock"] not in ("real", "lockstep"):
            from ..errors import InputError

            raise InputError(f"parameter drive_clock must be 'real' or 'lockstep', got {self.p['drive_clock']!r}")
        if not float(self.p["time_scale"]) > 0:
            from ..errors import InputError

            raise InputError(f"parameter time_scale must be positive, got {self.p['time_scale']!r}")
        self._msgs = {"Float64MultiArray": Float64MultiArray, "Float64": Float64, "String": String, "PointStamped": PointStamped,
                      "PoseArray": PoseArray}
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub_vel = node.create_publisher(Float64MultiArray, self.p["velocity_topic"], reliable)
        self.pub_laser = node.create_publisher(String, self.p["laser_topic"], reliable)
        self.pub_power = node.create_publisher(Float64, self.p["laser_power_topic"], reliable)
        self.pub_state = node.create_publisher(String, self.p["state_topic"], reliable)
        self.pub_spot = node.create_publisher(PointStamped, self.p["spot_topic"], reliable)
        self.pub_desired = node.create_publisher(PointStamped, self.p["desired_topic"], reliable)
        self.pub_path = node.create_publisher(PoseArray, self.p["path_topic"], latched)
        self.pub_plan = node.create_publisher(String, "/lasersteer/plan", latched)
        image_qos = qos_profile_sensor_data if self.p["image_qos"] == "sensor_data" else reliable
        node.create_subscription(Image, self.p["image_topic"], self._on_image, image_qos)
        node.create_subscription(Bool, self.p["interlock_topic"], self._on_interlock, reliable)
        if self.p["camera_info_topic"]:
            node.create_subscription(CameraInfo, self.p["camera_info_topic"], self._on_info, 1)
        for name, fn in (("start", self._srv_start), ("pause", self._srv_pause), ("resume", self._srv_resume),
                         ("abort", self._srv_abort)):
            node.create_service(Trigger, f"~/{name}", fn)
        self.started = bool(self.p["autostart"])
        self.steer = None
        self.plan = None
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lasersteer-plan")
        self._planning = None
        self._plan_stamp = -np.inf  # the stamp of the frame the plan is made from
        self._answered = None  # (stamp, velocity, laser, power, state) of the last frame stepped on
        self._t0: float | None = None
        self._last_image = None
        self._interlock = False
        self._safe_sent = False
        self._finished = False
        self.latencies_ms: list[float] = []
        self.late_answers = 0
        # (wall ns, velocity) of the commands published lately: what a drive held when an answer
        # reached it late. A second of them is plenty (a later answer is a fault, not a late one).
        self._sent_log: deque = deque(maxlen=max(8, int(round(1.0 / float(self.p["dt"])))))
        self.camera_info = None
        if self.p["plan"]:
            from ..planning.plan import Plan

            self._set_plan(Plan.load(self.p["plan"]))
        period = max(0.005, float(self.p["image_timeout_s"]) / 4)
        node.create_timer(period, self._watchdog)

    # -- planning -----------------------------------------------------------------------------
    def _set_plan(self, plan) -> None:
        from ..config import load_settings
        from ..control.steering import LaserSteering

        st = load_settings(self.p["config"] or None)
        n = int(self.p["n_actuators"])
        jac = [float(v) for v in self.p["jacobian"]]
        J = np.asarray(jac, float).reshape(2, n) if len(jac) == 2 * n and any(jac) else None
        rate = [float(v) for v in self.p["max_rate"]]
        weights = [float(v) for v in self.p["weights"]]
        self.plan = plan
        self.steer = LaserSteering(plan, dt=float(self.p["dt"]), n_actuators=n, jacobian=J,
                                   controller=self.p["controller"], config=st.control, gate=st.gate,
                                   detector=st.detector, monitor=st.monitor,
                                   max_rate=rate if len(rate) in (1, n) else None,
                                   weights=weights if len(weights) in (1, n) else None, background_detection=True)
        self._publish_path(plan)
        self.pub_plan.publish(self._msgs["String"](data=plan.to_json()))
        self._event("planned", f"{len(plan.regions)} regions")

    def _plan_from(self, frame: np.ndarray):
        from ..config import load_settings
        from ..pipeline import plan_scan

        st = load_settings(self.p["config"] or None)
        return plan_scan(frame, detector_config=st.detector, **st.planner.plan_kwargs())

    # -- callbacks ------------------------------------------------------------------------------
    def _on_info(self, msg) -> None:
        self.camera_info = msg

    def _on_interlock(self, msg) -> None:
        self._interlock = bool(msg.data)
        if self._interlock:
            self._publish_command(np.zeros(int(self.p["n_actuators"])), "off" if self._finished else "aim")

    def _on_image(self, msg, info) -> None:
        # Two arguments: rclpy passes the message info, whose times say when the frame was sent and
        # when it arrived, even when it waited behind a slow answer (the callback's own would not).
        t_in = time.perf_counter()
        info = info or {}
        rx_ns = int(info.get("received_timestamp") or 0) or time.time_ns()
        sent_ns = int(info.get("source_timestamp") or 0) or rx_ns
        self._last_image = time.monotonic()
        self._safe_sent = False
        stamp = _stamp_s(msg.header.stamp)
        try:
            frame = image_to_bgr(msg)
        except ValueError as exc:
            self._safe(str(exc))
            return
        if self._t0 is None:
            self._t0 = stamp
        if self.steer is None:
            if self._planning is None:
                self._planning = self._pool.submit(self._plan_from, frame.copy())
                self._plan_stamp = stamp
            if self._planning.done():
                try:
                    self._set_plan(self._planning.result())
                except Exception as exc:  # noqa: BLE001 - a failed plan is reported, and the node stays safe
                    self._planning = None
                    self._safe(f"planning failed: {exc}")
                    return
            if self.steer is None:
                self._publish_command(np.zeros(int(self.p["n_actuators"])), "aim")
                self._publish_state({"phase": "planning", "stamp": stamp})
                return
            if stamp <= self._plan_stamp:
                # The frame the plan was made from (sent again while the plan was made): the loop
                # starts on the next one, as in simulate(), where the plan's frame is not stepped on.
                self._t0 = None
                self._publish_command(np.zeros(self.steer.n), "aim")
                self._publish_state({"phase": "planned", "stamp": stamp})
                return
        if self._finished:
            self._safe("done")
            return
        if not self.started:
            self._publish_command(np.zeros(self.steer.n), "aim")
            self._publish_state({"phase": "waiting for start", "stamp": stamp})
            return
        if self._answered is not None and stamp <= self._answered[0]:
            # A frame answered already, delivered again (a publisher's retry, a duplicate): the same
            # answer again. Stepping on it would run the controller a period its drive never ran.
            # The surgical laser is not fired again on it: the gate passed it for the period it
            # answered, not for whenever the copy arrives.
            _, velocity, laser, power, state = self._answered
            if laser == "surgical":
                laser, power = "aim", 0.0
                state = {**state, "laser": "aim", "laser_power": 0.0}
            self._publish_command(velocity, laser, power)
            self._publish_state(state)
            return
        received = None
        real = self.p["drive_clock"] == "real"
        if real:
            received = 1e-9 * rx_ns * float(self.p["time_scale"]) - self._t0
        busy = self.steer.detecting  # a full detection shares the cores while this frame is answered
        cmd = self.steer.step(frame, stamp_s=stamp - self._t0, interlock=self._interlock, received_s=received)
        busy = busy or self.steer.detecting
        laser, power = cmd.laser, cmd.laser_power
        if cmd.done:
            self._finished = True
            laser, power = "off", 0.0
        self._publish_command(cmd.velocity if not cmd.done else np.zeros(self.steer.n), laser, power)
        # From the frame's arrival, so that the time it waited behind another callback (or for the
        # interpreter, while a detection runs) counts; the callback's own time beside it.
        latency = 1e-6 * (self._sent_log[-1][0] - rx_ns)
        callback = 1000.0 * (time.perf_counter() - t_in)
        if real and not cmd.done:
            self._check_deadline(sent_ns)
        if self.steer.plan_followed is not self.plan:
            # The opening transit was re-routed from where the identification left the spot (after
            # the command: the JSON takes a few ms that the control path does not wait for).
            self.plan = self.steer.plan_followed
            self._publish_path(self.plan)
            self.pub_plan.publish(self._msgs["String"](data=self.plan.to_json()))
        if cmd.measured_px is not None:
            self._publish_point(self.pub_spot, cmd.measured_px, msg.header.stamp)
        if cmd.desired_px is not None:
            self._publish_point(self.pub_desired, cmd.desired_px, msg.header.stamp)
        self.latencies_ms.append(latency)
        state = {"phase": cmd.phase, "stamp": stamp, "progress": self.steer.progress,
                 "faults": list(cmd.faults), "done": cmd.done, "region": cmd.region,
                 "desired": cmd.desired_px, "measured": cmd.measured_px,
                 "velocity": [float(v) for v in cmd.velocity], "laser": laser,
                 "laser_power": power,
                 "latency_ms": round(latency, 3), "callback_ms": round(callback, 3), "detecting": bool(busy),
                 "report": self.steer.report() if cmd.done else None}
        self._publish_state(state)
        self._answered = (stamp, cmd.velocity if not cmd.done else np.zeros(self.steer.n), laser, power,
                          {**state, "latency_ms": None, "callback_ms": None})

    def _watchdog(self) -> None:
        if not self.started or self._last_image is None or self._safe_sent:
            return
        if time.monotonic() - self._last_image > float(self.p["image_timeout_s"]):
            self._safe(f"no image for {self.p['image_timeout_s']} s")

    # -- services -------------------------------------------------------------------------------
    def _srv_start(self, request, response):
        self.started = True
        response.success, response.message = True, "started"
        return response

    def _srv_pause(self, request, response):
        if self.steer is not None:
            self.steer.pause()
        self._publish_command(np.zeros(int(self.p["n_actuators"])), "aim")
        response.success, response.message = True, "paused"
        return response

    def _srv_resume(self, request, response):
        if self.steer is not None:
            self.steer.resume()
        response.success, response.message = True, "resumed"
        return response

    def _srv_abort(self, request, response):
        if self.steer is not None:
            self.steer.abort()
        self._finished = True
        self._safe("aborted")
        response.success, response.message = True, "aborted: zero velocity, laser off"
        return response

    # -- output ---------------------------------------------------------------------------------
    def _check_deadline(self, frame_sent_ns: int) -> None:
        """Tell the steering what the drive ran if this frame's command went out after the drive's
        next period began (a drive that keeps the camera's period: a period after the frame was
        sent)."""
        period_ns = 1e9 * float(self.p["dt"]) / float(self.p["time_scale"])
        ran = command_run(list(self._sent_log), frame_sent_ns + period_ns,
                          float(self.p["drive_timeout_periods"]) * period_ns, self.steer.n)
        if ran is not None:
            self.late_answers += 1
            self.steer.drive_ran(ran)

    def _publish_command(self, velocity, laser: str, power: float | None = None) -> None:
        # Timed as it goes out (the message's own source time is taken just after).
        self._sent_log.append((time.time_ns(), np.asarray(velocity, float).copy()))
        self.pub_vel.publish(self._msgs["Float64MultiArray"](data=[float(v) for v in velocity]))
        self.pub_laser.publish(self._msgs["String"](data=laser))
        # Power goes out after the on/off state: a laser driver that reads both never sees a
        # surgical state with an older frame's power.
        self.pub_power.publish(self._msgs["Float64"](data=float(power if power is not None and laser == "surgical"
                                                                 else 0.0)))

    def _publish_state(self, state: dict) -> None:
        self.pub_state.publish(self._msgs["String"](data=json.dumps(state)))

    def _event(self, kind: str, detail: str) -> None:
        self._publish_state({"phase": "event", "event": kind, "detail": detail})

    def _publish_point(self, pub, xy, stamp) -> None:
        m = self._msgs["PointStamped"]()
        m.header.stamp = stamp
        m.header.frame_id = "image"
        m.point.x, m.point.y = float(xy[0]), float(xy[1])
        pub.publish(m)

    def _publish_path(self, plan) -> None:
        from geometry_msgs.msg import Pose

        msg = self._msgs["PoseArray"]()
        msg.header.frame_id = "image"
        for x, y in plan.path[::2]:
            pose = Pose()
            pose.position.x, pose.position.y = float(x), float(y)
            pose.orientation.w = 1.0
            msg.poses.append(pose)
        self.pub_path.publish(msg)

    def _safe(self, why: str) -> None:
        """Zero velocity and the laser off, now."""
        self._publish_command(np.zeros(int(self.p["n_actuators"])), "off")
        self._publish_state({"phase": "safe", "reason": why, "done": self._finished})
        self._safe_sent = True

    def shutdown(self) -> None:
        """Zero velocity and the laser off, then leave."""
        try:
            self._safe("shutdown")
        finally:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self.node.destroy_node()


def main(params: dict | None = None, ros_args: list[str] | None = None) -> int:
    """Run the steering node until shutdown (``lasersteer ros steer``)."""
    require_ros()
    import rclpy

    use_large_frame_transport()  # before the participant is made

    rclpy.init(args=ros_args)
    node = SteeringNode(params)
    try:
        rclpy.spin(node.node)
    except KeyboardInterrupt:
        pass
    finally:
        node.shutdown()
        if rclpy.ok():
            rclpy.shutdown()
    return 0
