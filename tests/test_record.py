"""MCAP recordings: a simulated run written, read back, re-scored to the same numbers; replay CLI."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("mcap_ros2")

from lasersteer.cli import main  # noqa: E402
from lasersteer.errors import InputError  # noqa: E402
from lasersteer.record import read_recording, replay  # noqa: E402
from lasersteer.sim.loop import SimConfig, simulate  # noqa: E402

QUICK = dict(seed=3, n_regions=1, region_radius_px=(12.0, 14.0), regions_from="truth", max_time_s=120.0)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    result = simulate(SimConfig(**QUICK), record=str(path))
    return path, result


def test_recording_holds_the_run(recorded):
    path, result = recorded
    rec = read_recording(path, with_frames=True)
    assert len(rec.trajectory) == len(result.trajectory)
    assert rec.plan.to_json() == result.plan.to_json()
    assert rec.labels.shape == result.labels.shape and (rec.labels == result.labels).all()
    assert len(rec.frames) > 0 and rec.frames[0].shape[:2] == result.labels.shape
    assert rec.run["seed"] == 3


def test_replay_rescores_to_the_same_numbers(recorded):
    path, result = recorded
    again = replay(path).metrics
    for key in ("coverage_pct", "collateral_pct", "surgical_frames_outside_allowed", "procedure_time_s",
                "completed"):
        assert again[key] == pytest.approx(result.metrics[key], abs=1e-6), key


def test_replay_command_writes_metrics_and_figures(recorded, tmp_path):
    path, result = recorded
    out = tmp_path / "replayed"
    assert main(["replay", str(path), "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["coverage_pct"] == pytest.approx(result.metrics["coverage_pct"])
    for name in ("overlay.png", "error.png"):
        assert (out / name).stat().st_size > 0


def test_a_file_that_is_not_a_recording_is_an_input_error(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    with pytest.raises(InputError):
        read_recording(bad)
    assert main(["replay", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_a_failed_run_leaves_no_half_written_recording(tmp_path):
    path = tmp_path / "run.mcap"
    with pytest.raises(Exception):
        simulate(SimConfig(**{**QUICK, "controller": "nonsense"}), record=str(path))
    assert not path.exists()
