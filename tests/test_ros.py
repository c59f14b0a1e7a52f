"""ROS 2: the nodes run in their own network namespace with loopback only (DDS discovery sends
multicast), with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST. Skipped where the ros extra is missing
or the machine refuses an unprivileged namespace."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent


def _ros_available() -> str | None:
    try:
        import rclpy  # noqa: F401
    except Exception as exc:  # noqa: BLE001
        return f"the ros extra is not installed ({exc})"
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip (iproute2) is missing"
    ok = subprocess.run(["unshare", "-rn", "true"], capture_output=True)
    if ok.returncode != 0:
        return "this machine refuses an unprivileged network namespace"
    return None


SKIP = _ros_available()
pytestmark = pytest.mark.skipif(SKIP is not None, reason=SKIP or "")


def _in_namespace(case: str, tmp_path: Path, timeout_s: float) -> dict:
    out = tmp_path / f"{case}.json"
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", ROS_DOMAIN_ID="17")
    cmd = f"ip link set lo up && {sys.executable} {HERE / 'ros_checks.py'} {case} {out}"
    run = subprocess.run(["unshare", "-rn", "sh", "-c", cmd], env=env, capture_output=True, text=True,
                         timeout=timeout_s)
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(out.read_text())


def test_zero_velocity_and_laser_off_after_an_image_loss_and_an_abort_and_no_second_shot_on_a_repeat(tmp_path):
    r = _in_namespace("safety", tmp_path, 120)
    assert r["moving_before_loss"]
    # A frame the surgical laser fired on, delivered again: the same motion, the aiming beam only.
    assert r["fired"]
    assert r["repeat_laser"] == "aim" and r["repeat_velocity_same"]
    # The watchdog's timeout (0.2 s) plus one frame period at most.
    assert r["zero_after_image_loss_s"] is not None and r["zero_after_image_loss_s"] <= 0.2 + 0.04 + 0.06
    assert r["laser_after_image_loss"] == "off"
    assert r["zero_after_abort_s"] is not None and r["zero_after_abort_s"] <= 0.04
    assert r["laser_after_abort"] == "off"
    assert r["after_abort_velocity_zero"]


def test_a_procedure_through_ros_completes_and_scores_as_in_process(tmp_path):
    r = _in_namespace("demo", tmp_path, 600)
    ros, sim = r["ros"], r["sim"]
    assert ros["completed"] and sim["completed"]
    assert ros["surgical_frames_outside_allowed"] == 0
    # In lockstep the two processes see the frames simulate() sees (the plan made from the first,
    # the loop starting on the next): on an idle machine the run repeats it frame for frame; on
    # a loaded one it can part by a frame (RESULTS, ROS, 2026-12-18), still within the 5 % of
    # issue 13. Shown to fail when the steering planned from the loop's first frame instead (seed
    # 3: mean error +5.9 %, time -6.5 %, collateral 0.55 against 0.16 %).
    assert abs(ros["coverage_pct"] - sim["coverage_pct"]) <= 1.0
    assert abs(ros["procedure_time_s"] - sim["procedure_time_s"]) <= 0.05 * sim["procedure_time_s"]
    assert abs(ros["mean_error_um"] - sim["mean_error_um"]) <= 0.05 * sim["mean_error_um"]
    assert abs(ros["collateral_pct"] - sim["collateral_pct"]) <= 0.1 * sim["collateral_pct"] + 0.1
    for name in ("metrics.json", "run.mcap", "overlay.png", "trajectory.csv"):
        assert name in r["files"]
