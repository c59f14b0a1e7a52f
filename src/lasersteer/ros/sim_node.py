"""The simulator node: the synthetic endoscope and drive on the far side of the steering node's topics.

It publishes the rendered frames (``sensor_msgs/Image``, bgr8, stamped with the simulated capture
time) at ``rate_hz`` times ``time_scale`` and takes the velocity and laser topics back. In
``lockstep`` (the default for ``lasersteer ros demo`` and the tests) it waits for the answer to
each frame before it moves the drive, so that a run repeats; otherwise it runs on its clock (a
frame every period, answered or not; the drive's period begins as each frame goes out) and uses
whatever command was sent before the period began, by the messages' source times: a frame left
unanswered runs the last velocity on with the surgical laser cut (the laser's deadman), and a
command older than two periods counts as zero velocity and the laser off (a dead controller does
not keep a robot moving). At the end it scores the run exactly as ``lasersteer simulate`` does
and writes metrics.json, the figures and run.mcap.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections import deque
from pathlib import Path

import numpy as np

from . import TOPICS, require_ros, use_large_frame_transport

__all__ = ["SimNode", "main"]


#: How long after a period's end it is closed as missed when no later command has come (share of a
#: period): a command sent just before the end may still wait behind another callback on a loaded
#: machine; the next frame waits as long, less than the half period the steering's arrival times
#: allow before they count a missed period.
_SILENT_SHARE = 0.3


def _source_ns(info) -> int:
    """When the publisher sent a message (wall ns), from rclpy's message info; now if unknown."""
    return int((info or {}).get("source_timestamp") or 0) or time.time_ns()


class SimNode:
    """The simulator as a node; see the module docstring.

    Args:
        config: the :class:`lasersteer.sim.loop.SimConfig` of the procedure.
        out: output folder (metrics.json, figures, run.mcap), or None.
        rate_hz, time_scale: the camera's rate, and how much faster than real time to run.
        lockstep: wait for each frame's answer before moving on.
        record: write run.mcap.
    """

    def __init__(self, config, out: str | Path | None = None, rate_hz: float = 25.0, time_scale: float = 1.0,
                 lockstep: bool = True, record: bool = True, node_name: str = "lasersteer_sim"):
        require_ros()
        from rclpy.node import Node
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Image
        from std_msgs.msg import Float64MultiArray, String

        from ..pipeline import plan_scan
        from ..sim.loop import sim_scene
        from ..sim.faults import FaultInjector
        from ..sim.family import make_drive

        self.config = cfg = config
        self.node = node = Node(node_name)
        self.out = None if out is None else Path(out)
        pc = cfg.plant
        self.dt = pc.dt_s
        self.drive = make_drive(cfg.drive, pc, pc.size_wh, arm_weight=cfg.arm_weight, arm_hold_gain=cfg.arm_hold_gain)
        self.scene, self._camera = sim_scene(cfg, self.drive)
        self.rng = np.random.default_rng(cfg.seed + 7919)
        self.inject = FaultInjector(cfg.faults, self.drive, np.random.default_rng(cfg.seed + 104729))
        self.history = [self.drive.spot_px().copy()]
        self.first = self.scene.render(self.history[-1], laser="aim", rng=self.rng)
        self.first = dataclasses.replace(self.first, image=self._camera(self.first.image, self.first.fov))
        self._plan_frame = True  # the first frame sent is this one, for the steering to plan from
        # The plan the steering node will make from the first frame, made here too only to score.
        self.plan = None
        self._plan_scan = plan_scan
        self.rows: list[dict] = []
        self.k = 0
        self.laser = "aim"
        self.power = 0.0  # the surgical laser's power share last commanded
        self.velocity = np.zeros(self.drive.n_actuators)
        self._cmd_wall = time.monotonic()
        self._waiting: float | None = None
        self._sent_wall = 0.0
        self.lockstep = bool(lockstep)
        self._resend = False
        self._retries = 0
        self._last_msg = None
        self._last_stamp = None
        self._prepared = None  # (pending row, message) of the next frame, rendered ahead of its tick
        # Free-running: when the period of the frame last sent ends (wall ns), and the commands
        # received lately with their source times: what the drive holds when an answer is late.
        self._deadline_ns = 0
        self._next_frame_ns = 0
        self._velocities: deque = deque(maxlen=64)
        self._lasers: deque = deque(maxlen=64)
        self.period = 1.0 / (rate_hz * time_scale)
        self.done = False
        self.report = None
        self.latencies_ms: list[float] = []
        self.callbacks_ms: list[float] = []
        self.detecting: list[bool] = []  # per answered frame: a full detection ran in the background
        self.recorder = None
        if record and self.out is not None:
            from ..record import Recorder

            self.out.mkdir(parents=True, exist_ok=True)
            self.recorder = Recorder(self.out / "run.mcap")
        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._Image = Image
        # Reliable: a best-effort subscriber (the steering's default) accepts it, and one that asks
        # for reliable delivery gets every frame.
        self.pub_image = node.create_publisher(Image, TOPICS["image"], QoSProfile(depth=5,
                                               reliability=ReliabilityPolicy.RELIABLE))
        node.create_subscription(Float64MultiArray, TOPICS["velocity"], self._on_velocity, reliable)
        node.create_subscription(String, TOPICS["laser"], self._on_laser, reliable)
        node.create_subscription(String, TOPICS["state"], self._on_state, reliable)
        from rclpy.qos import DurabilityPolicy

        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        node.create_subscription(String, "/lasersteer/plan", self._on_plan, latched)
        self.max_frames = int(cfg.max_time_s / self.dt)
        # In lockstep the next frame goes out as soon as the last one is answered; the timer only
        # starts the loop and catches a missing answer, so it need not spin faster than 100 Hz.
        # Free-running, the timer is fine-grained: frames go out on the camera's period, and a
        # period's end is judged by when each answer was sent, not by when its callback runs.
        node.create_timer(max(self.period, 0.01) if self.lockstep else min(self.period, 0.002), self._tick)
        self.t_id_end = None if cfg.jacobian == "estimated" else 0.0

    # -- inputs -----------------------------------------------------------------------------
    # Two arguments: rclpy passes the message info, whose source time (the publisher's clock when
    # it sent the message) says whether a command was out before a period began, however late the
    # callback runs.
    def _on_velocity(self, msg, info) -> None:
        if len(msg.data) == self.drive.n_actuators:
            self.velocity = np.asarray(msg.data, float)
            self._cmd_wall = time.monotonic()
            src = _source_ns(info)
            self._velocities.append((src, self.velocity))
            if not self.lockstep and self._waiting is not None and src > self._deadline_ns and not self._resend:
                self._advance(late=True)

    def _on_laser(self, msg, info) -> None:
        self.laser = msg.data if msg.data in ("off", "aim", "surgical") else "off"
        self._cmd_wall = time.monotonic()
        self._lasers.append((_source_ns(info), self.laser))

    def _on_state(self, msg, info) -> None:
        state = json.loads(msg.data)
        if state.get("phase") == "planned" and self._waiting is not None and \
                abs(state.get("stamp", np.nan) - self._waiting) < 1e-6:
            # The plan is made from the first frame: the procedure starts on the next one.
            self._waiting, self._resend, self._retries = None, False, 0
            self._publish_frame()
            return
        if state.get("phase") in ("planning", "event", "waiting for start") or "stamp" not in state:
            if state.get("phase") in ("planning", "waiting for start") and self._waiting is not None:
                self._answer(state, planning=True)
            return
        if self._waiting is not None and abs(state["stamp"] - self._waiting) < 1e-6:
            if not self.lockstep and _source_ns(info) > self._deadline_ns:
                return  # sent after its period began: the tick runs that period as a missed one
            self._answer(state)

    def _on_plan(self, msg) -> None:
        from ..planning.plan import Plan

        self.plan = Plan.from_json(msg.data)  # the plan the steering follows: the one to score against

    # -- the loop ---------------------------------------------------------------------------
    def _tick(self) -> None:
        if self.done:
            return
        if self._resend and self._last_msg is not None:
            if time.monotonic() - self._sent_wall < 0.1:
                return  # the steering is still planning: a frame every 100 ms is enough to tell it
            self._resend = False
            self._waiting = self._last_stamp
            self._sent_wall = time.monotonic()
            self.pub_image.publish(self._last_msg)
            self._deadline_ns = time.time_ns() + int(1e9 * self.period)
            return
        if not self.lockstep:
            self._advance(late=False)
            return
        if self._waiting is not None:
            if time.monotonic() - self._sent_wall > max(0.25, 5 * self.period):
                self._retries += 1
                if self._retries <= 20 and self._last_msg is not None:
                    # A best-effort image can be lost on the way: send it again before giving up on it
                    # (after about 5 s: lockstep waits for a slow answer, a loaded machine's first
                    # steps among them; the steering answers a frame it got twice with the same answer).
                    self._sent_wall = time.monotonic()
                    self.pub_image.publish(self._last_msg)
                else:
                    self._answer(None)  # the steering did not answer: zero velocity, laser off
            return
        self._send_frame()

    def _advance(self, late: bool) -> None:
        """Free-running: close the period of a frame left unanswered, and send the next frame when
        its time has come. ``late``: a command sent after the period ended has arrived, so every
        command sent before it has been taken (one publisher's messages keep their order);
        otherwise the period is closed a while after its end, for a steering that sends nothing."""
        now = time.time_ns()
        if self._waiting is not None:
            if not late and now < self._deadline_ns + _SILENT_SHARE * 1e9 * self.period:
                return
            # The frame went unanswered for its whole period: the drive ran what it held.
            self._answer(None)
        if not self.done and now >= self._next_frame_ns:
            # The camera keeps its period whatever the steering does.
            self._next_frame_ns = max(self._next_frame_ns + int(1e9 * self.period), now)
            self._send_frame()

    def _publish_frame(self) -> None:
        self._prepare_frame()
        self._send_frame()

    def _prepare_frame(self) -> None:
        """Render the next frame. Free-running, it is rendered as soon as the last period's motion is
        known and sent on the tick, so that a frame goes out when its period begins (rendering
        takes milliseconds, which the steering would otherwise lose from its period unseen)."""
        dt = self.dt
        k = self.k
        t_f = None if self.t_id_end is None else k * dt - self.t_id_end
        self.inject.plant_events(t_f, _NoSteer())
        true = self.drive.spot_px().copy()
        self.history.append(true)
        lag = self.drive.latency_frames + self.inject.extra_latency(t_f)
        i = max(0, len(self.history) - 1 - lag)
        shown = self.laser if self.laser != "off" else "aim"
        if self._plan_frame:
            # As simulate() plans: from the first frame, captured a period before the loop's first.
            self._plan_frame = False
            image, stamp = self.first.image, (i - 2) * dt
        else:
            frame = self.scene.render(self.history[i], laser=shown, rng=self.rng)
            image = self._camera(self.inject.camera(frame, t_f, self.scene, self.history[i], shown), frame.fov)
            stamp = (i - 1) * dt
        pending = {"k": k, "true": true, "t_f": t_f, "stamp": stamp, "image": image}
        if image is None:
            self._prepared = (pending, None)  # a dropped frame: nothing to send or answer
            return
        msg = self._Image()
        sec = int(np.floor(stamp + 1000.0))  # ROS time cannot be negative: offset by 1000 s
        msg.header.stamp.sec = sec
        msg.header.stamp.nanosec = int(round((stamp + 1000.0 - sec) * 1e9)) % 1_000_000_000
        msg.header.frame_id = "camera"
        msg.height, msg.width = image.shape[:2]
        msg.encoding = "bgr8"
        msg.step = 3 * msg.width
        msg.data = image.tobytes()
        self._prepared = (pending, msg)

    def _send_frame(self) -> None:
        if self._prepared is None:
            self._prepare_frame()
        (pending, msg), self._prepared = self._prepared, None
        self._pending = pending
        self._waiting = pending["stamp"]
        self._sent_wall = time.monotonic()
        if msg is None:
            self._deadline_ns = time.time_ns()
            self._answer(None)  # a dropped frame: nothing to answer
            return
        self._waiting = self._last_stamp = float(msg.header.stamp.sec) + 1e-9 * msg.header.stamp.nanosec
        self._last_msg = msg
        if self.recorder is not None:
            self.recorder.frame(pending["image"], pending["stamp"])
        self.pub_image.publish(msg)
        # The period ends a period after the frame went out (its message's source time, which the
        # steering reads, is taken at the end of the publication).
        self._deadline_ns = time.time_ns() + int(1e9 * self.period)

    def _held(self) -> tuple[np.ndarray, str]:
        """The velocity and laser a missed period runs: the newest sent before it began."""
        deadline = self._deadline_ns
        v = next(((t, v) for t, v in reversed(self._velocities) if t <= deadline), None)
        if v is None or deadline - v[0] > 2e9 * self.period:
            return np.zeros(self.drive.n_actuators), "off"
        laser = next((x for t, x in reversed(self._lasers) if t <= deadline), "off")
        return v[1], ("aim" if laser == "surgical" else laser)

    def _answer(self, state: dict | None, planning: bool = False) -> None:
        p = self._pending
        self._waiting = None
        self._retries = 0
        dt = self.dt
        stale = time.monotonic() - self._cmd_wall > 2 * self.period and not self.lockstep
        power = self.power
        if state is not None and "velocity" in state:
            velocity, laser = np.asarray(state["velocity"], float), state.get("laser", "off")
            power = float(state.get("laser_power", 1.0))
        elif planning:
            velocity, laser = np.zeros(self.drive.n_actuators), "aim"
        elif state is None and not self.lockstep:
            # A frame the steering missed: the drive runs the last command sent before the period
            # began on (a forward command controller holds it; none within its timeout: it stops),
            # and the laser's deadman cuts a surgical command not renewed.
            velocity, laser = self._held()
        elif state is None or stale:
            velocity, laser = np.zeros(self.drive.n_actuators), "off" if state is None else self.laser
        else:
            velocity, laser = self.velocity, self.laser
        if planning:
            # The steering plans from this first frame: it is sent again until the plan is ready, and
            # does not count (as in simulate(), where the plan is made before the loop).
            self._resend = True
            return
        phase = (state or {}).get("phase", "paused")
        if phase != "identify" and self.t_id_end is None:
            self.t_id_end = p["k"] * dt
        if state is not None and state.get("latency_ms") is not None:
            self.latencies_ms.append(float(state["latency_ms"]))
            if state.get("callback_ms") is not None:
                self.callbacks_ms.append(float(state["callback_ms"]))
            self.detecting.append(bool(state.get("detecting")))
        desired, measured = (state or {}).get("desired"), (state or {}).get("measured")
        row = {"t_s": p["k"] * dt, "frame": p["k"], "phase": phase, "region": (state or {}).get("region"),
               "desired_x": None if desired is None else desired[0], "desired_y": None if desired is None else desired[1],
               "measured_x": None if measured is None else measured[0],
               "measured_y": None if measured is None else measured[1], "true_x": float(p["true"][0]),
               "true_y": float(p["true"][1]), "laser": laser, "tissue_dx": 0.0, "tissue_dy": 0.0,
               "injected": ";".join(f.kind for f in self.inject.active(p["t_f"])),
               "detected": ";".join((state or {}).get("faults") or []),
               "laser_on_s": dt if laser == "surgical" else 0.0, "knocked": self.inject.knocked(p["t_f"]),
               "missed": state is None and p.get("image") is not None,
               "laser_power": power if laser == "surgical" else 0.0}
        self.rows.append(row)
        if self.recorder is not None:
            self.recorder.command(velocity, laser, row["t_s"], row["laser_power"])
            self.recorder.row(row)
        self.laser, self.power = laser, (power if laser == "surgical" else 0.0)
        self.drive.apply(velocity, dt)
        self.k += 1
        finished = bool(state and state.get("done"))
        if finished:
            self.report = state.get("report")
        if finished or self.k >= self.max_frames:
            self._finish(timed_out=not finished)
        elif self.lockstep:
            self._publish_frame()
        elif self._prepared is None:
            self._prepare_frame()  # sent on the next tick

    def _finish(self, timed_out: bool) -> None:
        from .._version import __version__
        from ..metrics import score_run
        from ..sim.loop import RunResult, config_dict, write_recording_tail

        self.done = True
        cfg = self.config
        end = self.drive.spot_px()
        last = self.rows[-1] if self.rows else {}
        self.rows.append({**last, "t_s": len(self.rows) * self.dt, "frame": len(self.rows), "true_x": float(end[0]),
                          "true_y": float(end[1]), "laser": "off", "phase": "done"})
        if self.plan is None:
            self.plan = self._plan_scan(self.first.image, spot_diameter_px=cfg.spot_diameter_px,
                                        mm_per_px=cfg.plant.mm_per_px, overlap=cfg.overlap,
                                        edge_offset_px=cfg.edge_offset_px, small_regions="treat",
                                        detector_config=cfg.detector)
        report = dict(self.report or {})
        if timed_out:
            report = {**report, "completed": False, "stop_reason": f"time limit of {cfg.max_time_s:.0f} s reached"}
        metrics = {"lasersteer_version": __version__, "seed": cfg.seed, "controller": cfg.controller,
                   "jacobian": cfg.jacobian, "regions_from": "detection", "through": "ROS 2 (two processes)"}
        scored, dose = score_run(self.plan, self.rows, self.scene.labels, spot_diameter_px=cfg.spot_diameter_px,
                                 mm_per_px=cfg.plant.mm_per_px, dt_s=self.dt, controller=cfg.controller,
                                 report=report, injected=cfg.faults)
        metrics.update(scored)
        lat = np.array(self.latencies_ms) if self.latencies_ms else np.zeros(1)
        busy = lat[np.array(self.detecting, bool)] if self.detecting else np.zeros(0)
        metrics.update({"config": config_dict(cfg), "image_to_command_ms_median": float(np.median(lat)),
                        "image_to_command_ms_p99": float(np.percentile(lat, 99)),
                        "frames_answered_while_detecting": int(len(busy)),
                        "image_to_command_ms_median_while_detecting": float(np.median(busy)) if len(busy) else None,
                        "callback_ms_median": float(np.median(self.callbacks_ms)) if self.callbacks_ms else None,
                        "callback_ms_p99": float(np.percentile(self.callbacks_ms, 99)) if self.callbacks_ms else None,
                        "frames_missed": int(sum(bool(r.get("missed")) for r in self.rows)),
                        "late_answers": (self.report or {}).get("late_answers"),
                        "image_to_command_ms_p99_while_detecting":
                            float(np.percentile(busy, 99)) if len(busy) else None})
        self.result = RunResult(cfg, self.plan, self.rows, metrics, self.scene.labels, self.first.image, None, dose)
        if self.out is not None:
            from ..io import write_run

            write_run(self.result, self.out)
            if self.recorder is not None:
                write_recording_tail(self.recorder, self.result)
                self.recorder.close()


class _NoSteer:
    """The fault injector asks the steering which region it treats (blood over it); across processes
    the simulator does not know: the first region."""

    tracker = None

    @staticmethod
    def current_region():
        return 1

    @staticmethod
    def next_region():
        return 1


def main(config, out, rate_hz: float = 25.0, time_scale: float = 1.0, lockstep: bool = True, record: bool = True,
         ros_args: list[str] | None = None) -> int:
    """Run the simulator node until the procedure ends (``lasersteer ros sim``)."""
    require_ros()
    import rclpy

    use_large_frame_transport()  # before the participant is made

    rclpy.init(args=ros_args)
    sim = SimNode(config, out, rate_hz, time_scale, lockstep, record)
    try:
        while rclpy.ok() and not sim.done:
            rclpy.spin_once(sim.node, timeout_sec=0.05)
    except KeyboardInterrupt:
        pass
    finally:
        sim.node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    m = getattr(sim, "result", None)
    return 0 if m is not None and m.metrics["completed"] else 3
