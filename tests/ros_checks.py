"""ROS 2 checks, run by tests/test_ros.py inside their own network namespace (loopback only).

    unshare -rn sh -c 'ip link set lo up; python tests/ros_checks.py CASE OUT.json'

Cases: ``safety`` (zero velocity and the laser off after an image loss and after an abort; a
frame delivered twice never fires the surgical laser twice),
``demo`` (a whole procedure through two processes, compared with the in-process simulation).
Each writes its measurements as JSON.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np


def _spin_until(executor, cond, timeout_s: float) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        executor.spin_once(timeout_sec=0.005)
        if cond():
            return True
    return False


def safety() -> dict:
    """A steering node with a plan; a frame it fired on, delivered again; a camera that stops; then an abort."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image
    from std_msgs.msg import Float64MultiArray, String
    from std_srvs.srv import Trigger

    from lasersteer.pipeline import plan_scan
    from lasersteer.ros.steer_node import SteeringNode
    from lasersteer.sim.endoscope import make_scene

    out = {}
    tmp = Path(sys.argv[2]).with_suffix(".plan.json")
    scene = make_scene(3, n_regions=1, radius_px=(12.0, 14.0), keep_clear_xy=(384, 288), keep_clear_px=40)
    first = scene.render((384.0, 288.0), laser="aim")
    plan_scan(first.image, labels=scene.labels, start=(384.0, 288.0)).save(tmp)
    # The plant below shows each command's motion in the next frame: no camera latency.
    settings = tmp.with_suffix(".toml")
    settings.write_text("[control]\nlatency_frames = 0\n")
    rclpy.init()
    steer = SteeringNode({"plan": str(tmp), "config": str(settings), "n_actuators": 2, "jacobian": [30.0, 0.0, 0.0, 30.0],
                          "max_rate": [5.0], "image_timeout_s": 0.2, "image_qos": "reliable",
                          # The plant below runs each command for one period, whenever the frame comes.
                          "drive_clock": "lockstep"})
    test = Node("test")
    got: list[tuple[float, list, str]] = []
    laser = {"state": None}
    test.create_subscription(Float64MultiArray, "/lasersteer/joint_velocity",
                             lambda m: got.append((time.monotonic(), list(m.data))), 10)
    lasers: list[str] = []

    def on_laser(m) -> None:
        laser.update(state=m.data, t=time.monotonic())
        lasers.append(m.data)

    test.create_subscription(String, "/lasersteer/laser", on_laser, 10)
    # Each answer's state names the frame it answers (its stamp): an answer is read by its frame,
    # never by its place in the stream (under load a watchdog message or a late answer between
    # frames shifted the count, and the repeat below was read against another frame's answer).
    states: list[dict] = []
    test.create_subscription(String, "/lasersteer/state", lambda m: states.append(json.loads(m.data)), 100)

    def answers_to(m) -> list[dict]:
        st = m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec
        return [x for x in states if x.get("stamp") is not None and abs(x["stamp"] - st) < 1e-6 and "laser" in x]
    pub = test.create_publisher(Image, "/camera/image_raw", QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE))
    abort = test.create_client(Trigger, "/lasersteer/abort")
    ex = SingleThreadedExecutor()
    ex.add_node(steer.node)
    ex.add_node(test)
    _spin_until(ex, lambda: pub.get_subscription_count() > 0, 5.0)

    def send(k: int, xy):
        img = scene.render(xy, laser="aim").image
        m = Image()
        m.header.stamp.sec, m.header.stamp.nanosec = 1000 + k // 25, int((k % 25) * 0.04 * 1e9)
        m.height, m.width, m.encoding, m.step = img.shape[0], img.shape[1], "bgr8", 3 * img.shape[1]
        m.data = img.tobytes()
        pub.publish(m)
        return m

    q = np.zeros(2)
    fired = None
    for k in range(250):  # steer a while (the spot moves as commanded), until the surgical laser fires
        n0, l0 = len(got), len(lasers)
        msg = send(k, np.array([384.0, 288.0]) + 30.0 * q)
        _spin_until(ex, lambda: len(got) > n0 and len(lasers) > l0 and answers_to(msg), 5.0)
        if got:
            q = q + np.asarray(got[-1][1]) * 0.04
        mine = answers_to(msg)
        if k >= 40 and mine and mine[-1]["laser"] == "surgical":
            fired = msg
            break
    moving = any(np.any(np.asarray(v) != 0) for _, v in got)
    out["fired"] = fired is not None
    if fired is not None:
        # The same frame delivered again (a publisher's retry): the same motion, never a second shot.
        first = answers_to(fired)[-1]
        n_before = len(answers_to(fired))
        pub.publish(fired)
        _spin_until(ex, lambda: len(answers_to(fired)) > n_before, 5.0)
        again = answers_to(fired)[n_before:]
        out["repeat_laser"] = again[0]["laser"] if again else None
        out["repeat_velocity_same"] = bool(again and np.allclose(again[0]["velocity"], first["velocity"]))
    k0 = k + 1
    t_last = time.monotonic()
    n0 = len(got)
    _spin_until(ex, lambda: any(t > t_last and not np.any(v) for t, v in got[n0:]) and laser["state"] == "off", 2.0)
    zero_after = next((t - t_last for t, v in got[n0:] if not np.any(v)), None)
    out["moving_before_loss"] = bool(moving)
    out["zero_after_image_loss_s"] = zero_after
    out["laser_after_image_loss"] = laser["state"]
    # Frames again, then an abort.
    for k in range(k0, k0 + 10):
        n1 = len(got)
        send(k, np.array([384.0, 288.0]) + 30.0 * q)
        _spin_until(ex, lambda: len(got) > n1, 1.0)
    _spin_until(ex, lambda: abort.service_is_ready(), 5.0)
    t_abort = time.monotonic()
    n2 = len(got)
    fut = abort.call_async(Trigger.Request())
    _spin_until(ex, lambda: fut.done() and any(not np.any(v) for _, v in got[n2:]) and laser["state"] == "off", 2.0)
    out["zero_after_abort_s"] = next((t - t_abort for t, v in got[n2:] if not np.any(v)), None)
    out["laser_after_abort"] = laser["state"]
    # A frame after the abort is answered safely too.
    n3 = len(got)
    send(k0 + 20, np.array([384.0, 288.0]) + 30.0 * q)
    _spin_until(ex, lambda: len(got) > n3, 1.0)
    out["after_abort_velocity_zero"] = bool(len(got) > n3 and not np.any(got[-1][1]))
    steer.shutdown()
    test.destroy_node()
    rclpy.shutdown()
    return out


def demo() -> dict:
    """A whole procedure through ROS, and the same seed in-process."""
    from lasersteer.cli import _ros_sim_config
    from lasersteer.ros.demo import run_demo
    from lasersteer.sim.loop import simulate

    folder = Path(sys.argv[2]).with_suffix("")
    # Four times real time: fast, yet with headroom on a loaded 2-core machine (at 8x a busy machine
    # answered frames late and the run paused for them).
    m_ros = run_demo(folder, seed=3, regions=2, time_scale=4.0, timeout_s=500)
    m_sim = simulate(_ros_sim_config(3, 2, "panda")).metrics
    keys = ("completed", "coverage_pct", "coverage_planned_pct", "mean_error_um", "procedure_time_s",
            "collateral_pct", "surgical_frames_outside_allowed", "image_to_command_ms_median")
    return {"ros": {k: m_ros.get(k) for k in keys}, "sim": {k: m_sim.get(k) for k in keys},
            "files": sorted(p.name for p in folder.iterdir())}


if __name__ == "__main__":
    case = sys.argv[1]
    result = {"safety": safety, "demo": demo}[case]()
    Path(sys.argv[2]).write_text(json.dumps(result))
