"""ROS 2 benchmark: one procedure through the two nodes against the same procedure in process.

    unshare -rn sh -c 'ip link set lo up; python benchmarks/bench_ros.py [--seed 0] [--regions 3] [--time-scale 1]
        [--free-running] [--recheck 0.2]'

DDS discovery multicasts: run it in its own network namespace with loopback only, as above
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` is set too). ``lasersteer ros demo`` starts the
steering node and the simulator node as two processes. In lockstep (the default) each frame
waits for its answer, so the run is reproducible but faster than 25 Hz; with ``--free-running``
the simulator publishes at the camera's 25 Hz times ``--time-scale`` whether or not a frame
was answered, as a camera does. Printed: the run's metrics beside ``simulate`` with the same
configuration (the ``ros sim`` one: follow, estimated Jacobian, regions from detection), and
the steering node's time from an image's arrival to its command's publication, every frame.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _common import git_rev, machine  # noqa: E402

KEYS = (("mean_error_um", "mean error µm"), ("std_error_um", "STD µm"), ("coverage_pct", "cover of the residue %"),
        ("coverage_planned_pct", "cover of the planned regions %"), ("collateral_pct", "collateral %"),
        ("procedure_time_s", "procedure time s"), ("identification_time_s", "identification s"),
        ("fault_events", "fault events"), ("surgical_frames_outside_allowed", "surgical frames outside"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--regions", type=int, default=3)
    ap.add_argument("--time-scale", type=float, default=1.0)
    ap.add_argument("--free-running", action="store_true",
                    help="the simulator publishes at 25 Hz x time scale whether or not a frame was answered")
    ap.add_argument("--out", type=Path, default=None, help="keep the ROS run's files here")
    ap.add_argument("--recheck", type=float, default=0.0, metavar="S",
                    help="the steering looks for residues again every S seconds (a full detection in its "
                         "worker thread, control.recheck_every_s), so that frames are answered while one runs")
    a = ap.parse_args()

    from lasersteer.cli import _ros_sim_config
    from lasersteer.ros.demo import run_demo
    from lasersteer.sim import simulate

    out = a.out or Path(tempfile.mkdtemp(prefix="bench_ros."))
    ros = run_demo(out, seed=a.seed, regions=a.regions, time_scale=a.time_scale, free_running=a.free_running,
                   recheck_every_s=a.recheck)
    local = simulate(_ros_sim_config(a.seed, a.regions, "panda")).metrics
    mode = "free-running camera" if a.free_running else "lockstep (each frame waits for its answer)"
    print(f"ROS 2 against in-process, seed {a.seed}, {a.regions} regions, time scale {a.time_scale:g}, {mode} -- "
          f"{machine()}, git {git_rev()}\n")
    print("| metric | through ROS 2 | in process | difference |\n|---|---|---|---|")
    for key, name in KEYS:
        r, s = ros.get(key), local.get(key)
        diff = "-" if not s else f"{100 * (r - s) / abs(s):+.1f} %"
        print(f"| {name} | {r:.2f} | {s:.2f} | {diff} |")
    print(f"| completed | {ros['completed']} | {local['completed']} | |")
    print(f"\nimage received to command published: {ros['image_to_command_ms_median']:.2f} ms median, "
          f"{ros['image_to_command_ms_p99']:.2f} ms p99 ({ros['frames']} frames)")
    if ros.get("callback_ms_median") is not None:
        print(f"of which the steering's callback itself: {ros['callback_ms_median']:.2f} ms median, "
              f"{ros['callback_ms_p99']:.2f} ms p99 (the rest: the frame waiting for it)")
    if a.free_running:
        print(f"periods the simulator ran without the frame's answer (missed): {ros.get('frames_missed')}; "
              f"answers the steering found late and told it of (drive_ran): {ros.get('late_answers')}")
    busy = ros.get("frames_answered_while_detecting") or 0
    if busy:
        print(f"of which answered while a full detection ran in the background: "
              f"{ros['image_to_command_ms_median_while_detecting']:.2f} ms median, "
              f"{ros['image_to_command_ms_p99_while_detecting']:.2f} ms p99 ({busy} frames)")
    else:
        print("no frame was answered while a full detection ran in the background (see --recheck)")
    unplanned = ros.get("unplanned_residues")
    if a.recheck > 0 and unplanned is not None:
        print(f"residues the rechecks found outside the plan: {len(unplanned)}")


if __name__ == "__main__":
    main()
