"""ROS 2 transport: how long a camera frame takes from its reception to the subscriber's callback.

    unshare -rn sh -c 'ip link set lo up; python benchmarks/bench_ros_transport.py [--frames 300]'

Two bare rclpy processes (no lasersteer code on the path): one publishes ``sensor_msgs/Image``
(bgr8, reliable) at 25 Hz, the other times, for every frame, the middleware's reception time
(the message info's ``received_timestamp``) to its callback's start, and the source time to
the reception. Each frame size with Fast DDS's default transports and with the profile the
lasersteer nodes load (``lasersteer/ros/fastdds_large_frames.xml``). The first 20 frames
(discovery) are not counted. Run it in its own network namespace (DDS discovery multicasts).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from _common import git_rev, machine, table  # noqa: E402

PROFILE = ROOT / "src" / "lasersteer" / "ros" / "fastdds_large_frames.xml"
SIZES = ((576, 768), (288, 384), (1080, 1920))


def publisher(h: int, w: int, frames: int) -> None:
    import numpy as np
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    rclpy.init()
    node = Node("frames")
    pub = node.create_publisher(Image, "/frames", QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
    img = np.random.default_rng(0).integers(0, 255, (h, w, 3), dtype=np.uint8)
    msg = Image()
    msg.height, msg.width, msg.encoding, msg.step = h, w, "bgr8", 3 * w
    msg.data = img.tobytes()
    t_end = time.monotonic() + 10.0
    while pub.get_subscription_count() == 0 and time.monotonic() < t_end:
        rclpy.spin_once(node, timeout_sec=0.05)
    time.sleep(0.5)
    t_next = time.monotonic()
    for i in range(frames + 20):
        msg.header.stamp.sec = i
        pub.publish(msg)
        t_next += 0.04
        time.sleep(max(0.0, t_next - time.monotonic()))
    time.sleep(0.5)
    rclpy.shutdown()


def subscriber(frames: int, out: str) -> None:
    import rclpy
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    rclpy.init()
    node = Node("timer")
    wait, transit = [], []

    def on(msg, info) -> None:
        t = time.time_ns()
        rx, tx = info.get("received_timestamp"), info.get("source_timestamp")
        wait.append(1e-6 * (t - rx))
        transit.append(1e-6 * (rx - tx))

    node.create_subscription(Image, "/frames", on, QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE),
                             raw=False)
    t_end = time.monotonic() + 20.0 + 0.04 * frames
    while len(wait) < frames + 20 and time.monotonic() < t_end:
        rclpy.spin_once(node, timeout_sec=0.05)
    Path(out).write_text(json.dumps({"wait": wait[20:], "transit": transit[20:]}))
    rclpy.shutdown()


def pair(h: int, w: int, frames: int, profile: bool, tmp: Path) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("FASTDDS_DEFAULT_PROFILES_FILE", "FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_BUILTIN_TRANSPORTS")}
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    if profile:
        env["FASTDDS_DEFAULT_PROFILES_FILE"] = str(PROFILE)
    out = tmp / f"{h}x{w}_{int(profile)}.json"
    me = [sys.executable, __file__]
    sub = subprocess.Popen(me + ["--role", "sub", "--frames", str(frames), "--result", str(out)], env=env)
    subprocess.run(me + ["--role", "pub", "--frames", str(frames), "--size", f"{h}x{w}"], env=env, check=True)
    sub.wait(timeout=60)
    return json.loads(out.read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--role", choices=("pub", "sub"), default=None, help=argparse.SUPPRESS)
    ap.add_argument("--size", default="576x768", help=argparse.SUPPRESS)
    ap.add_argument("--result", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.role == "pub":
        h, w = map(int, a.size.split("x"))
        return publisher(h, w, a.frames)
    if a.role == "sub":
        return subscriber(a.frames, a.result)

    import tempfile

    import numpy as np

    tmp = Path(tempfile.mkdtemp(prefix="bench_ros_transport."))
    rows = []
    for h, w in SIZES:
        for profile in (False, True):
            r = pair(h, w, a.frames, profile, tmp)
            wt, tr = np.array(r["wait"]), np.array(r["transit"])
            rows.append([f"{w}x{h} ({3 * w * h / 1e6:.2f} MB)", "lasersteer profile" if profile else "Fast DDS default",
                         len(wt), f"{np.median(tr):.2f}", f"{np.median(wt):.2f}", f"{np.percentile(wt, 99):.2f}"])
    print(f"Image reception to callback, 25 Hz, reliable -- {machine()}, git {git_rev()}\n")
    print(table(["frame", "transports", "frames", "source to reception ms (median)", "reception to callback ms (median)",
                 "p99"], rows))


if __name__ == "__main__":
    main()
