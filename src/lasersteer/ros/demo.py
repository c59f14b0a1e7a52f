"""``lasersteer ros demo``: the steering node and the simulator node as two processes, one procedure.

The simulator node writes metrics.json (the same metrics as ``lasersteer simulate``), the figures
and run.mcap into the output folder; the steering node is stopped when the procedure ends.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from ..errors import ProcedureIncomplete

__all__ = ["run_demo", "panda_steer_params"]


def panda_steer_params(free_running: bool = False, time_scale: float = 1.0) -> dict:
    """The steering node's parameters for the simulated Panda + tool (9 actuators)."""
    # Reliable images: the demo runs the simulator in lockstep, and a lost frame would stall it.
    return {"n_actuators": 9, "max_rate": [1.0], "weights": [200.0] * 7 + [1.0, 1.0], "dt": 0.04,
            "image_qos": "reliable", "drive_clock": "real" if free_running else "lockstep",
            "time_scale": float(time_scale)}


def run_demo(out: Path, seed: int = 0, regions: int = 3, time_scale: float = 8.0, timeout_s: float = 900.0,
             extra_env: dict | None = None, free_running: bool = False, recheck_every_s: float = 0.0) -> dict:
    """Run both nodes; return the metrics (raises ProcedureIncomplete when the run did not complete).

    ``free_running``: the simulator publishes at its rate whether or not a frame was answered, as a
    real camera does (default: lockstep, each frame waits for its answer: reproducible).
    ``recheck_every_s`` > 0: the steering looks for residues again this often
    (``control.recheck_every_s``, written to ``steer.toml`` in ``out`` as its config)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, **(extra_env or {}))
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    params = out / "steer_params.json"
    metrics_path = out / "metrics.json"
    # A metrics file left by an earlier run in the same folder must not be read as this run's.
    metrics_path.unlink(missing_ok=True)
    steer_params = panda_steer_params(free_running, time_scale)
    if recheck_every_s > 0:
        (out / "steer.toml").write_text(f"[control]\nrecheck_every_s = {float(recheck_every_s)}\n")
        steer_params["config"] = str(out / "steer.toml")
    params.write_text(json.dumps(steer_params))
    cmd = [sys.executable, "-m", "lasersteer"]
    steer = subprocess.Popen(cmd + ["-q", "ros", "steer", "--params", str(params)], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(0.5)
        sim = subprocess.run(cmd + ["-q", "ros", "sim", "--out", str(out), "--seed", str(seed), "--regions",
                                    str(regions), "--time-scale", str(time_scale)]
                             + (["--free-running"] if free_running else []),
                             env=env, capture_output=True, text=True, timeout=timeout_s)
    finally:
        steer.send_signal(signal.SIGINT)
        try:
            steer.wait(timeout=10)
        except subprocess.TimeoutExpired:
            steer.kill()
    if not metrics_path.exists():
        err = (sim.stderr or "").strip().splitlines()
        raise ProcedureIncomplete(f"the ROS run wrote no metrics ({err[-1] if err else 'no output'})")
    metrics = json.loads(metrics_path.read_text())
    if not metrics.get("completed"):
        raise ProcedureIncomplete(f"{metrics.get('stop_reason') or 'not completed'} (outputs in {out})")
    return metrics
