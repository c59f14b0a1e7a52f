import json
import os

import cv2
import numpy as np
import pytest

from lasersteer.cli import main


def test_plan_command_writes_plan_and_overlay(files):
    tmp, img, lab, start = files
    out, ov = tmp / "plan.json", tmp / "plan.png"
    rc = main(["plan", str(img), "--labels", str(lab), "--start", f"{start[0]},{start[1]}", "--pattern", "raster",
               "--out", str(out), "--overlay", str(ov)])
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["pattern"] == "raster" and len(data["regions"]) == 3
    pic = cv2.imread(str(ov))
    assert pic.shape == (1152, 1536, 3)  # drawn at twice the camera resolution
    magenta = (pic[..., 2] > 180) & (pic[..., 1] < 90) & (pic[..., 0] > 180)
    assert magenta.sum() > 50  # the magenta path is drawn


def test_plan_command_plans_the_dose_unless_asked_for_full_power(files, capsys):
    tmp, img, lab, start = files
    args = ["plan", str(img), "--labels", str(lab), "--start", f"{start[0]},{start[1]}"]
    assert main(args + ["--out", str(tmp / "dose.json")]) == 0
    assert main(args + ["--full-power", "--out", str(tmp / "full.json")]) == 0
    dose, full = (json.loads((tmp / n).read_text()) for n in ("dose.json", "full.json"))
    scans = [s for s in dose["segments"] if s["kind"] == "scan" and len(s["points"]) > 1]
    assert scans and all(len(s["power"]) == len(s["points"]) for s in scans)
    assert min(min(s["power"]) for s in scans) < 0.8  # not full power everywhere
    assert not any("power" in s for s in full["segments"])
    assert [s["points"] for s in dose["segments"]] == [s["points"] for s in full["segments"]]
    capsys.readouterr()
    _one_line_error(capsys, args + ["--spot-profile", "donut", "--out", str(tmp / "x.json")], "spot profile")
    assert not (tmp / "x.json").exists()


def test_help_lists_every_pattern(capsys):
    from typer.testing import CliRunner
    from lasersteer.cli import app
    from lasersteer import PATTERNS

    res = CliRunner().invoke(app, ["plan", "--help"], terminal_width=200)
    for p in PATTERNS:
        assert p in res.output


def _one_line_error(capsys, argv, needle):
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("lasersteer: error:") and needle in err[0], err


def test_missing_file(capsys, files, tmp_path):
    tmp, img, lab, _ = files
    _one_line_error(capsys, ["plan", str(tmp / "nope.png"), "--labels", str(lab), "--start", "1,1",
                             "--out", str(tmp / "p.json")], "not found")
    assert not (tmp / "p.json").exists()


def test_empty_mask(capsys, files):
    tmp, img, lab, _ = files
    empty = tmp / "empty.png"
    cv2.imwrite(str(empty), np.zeros((576, 768), np.uint8))
    _one_line_error(capsys, ["plan", str(img), "--labels", str(empty), "--start", "1,1", "--out", str(tmp / "p.json")],
                    "empty")
    assert not (tmp / "p.json").exists()


def test_non_image_file(capsys, files):
    tmp, img, lab, _ = files
    junk = tmp / "junk.png"
    junk.write_bytes(os.urandom(300))
    _one_line_error(capsys, ["plan", str(junk), "--labels", str(lab), "--start", "1,1", "--out", str(tmp / "p.json")],
                    "not a readable image")


def test_bad_start_and_unknown_pattern(capsys, files):
    tmp, img, lab, _ = files
    _one_line_error(capsys, ["plan", str(img), "--labels", str(lab), "--start", "abc", "--out", str(tmp / "p.json")],
                    "--start")
    _one_line_error(capsys, ["plan", str(img), "--labels", str(lab), "--start", "1,1", "--pattern", "zigzag",
                             "--out", str(tmp / "p.json")], "unknown pattern")


def test_without_labels_and_start_detects_both(files):
    tmp, img, lab, start = files
    out = tmp / "auto.json"
    assert main(["plan", str(img), "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert np.hypot(data["start"][0] - start[0], data["start"][1] - start[1]) < 0.5
    assert len(data["regions"]) == 3


def test_no_spot_in_the_image_is_a_clear_error(capsys, files):
    from lasersteer.sim.endoscope import make_scene

    tmp, img, lab, _ = files
    dark = tmp / "nospot.png"
    cv2.imwrite(str(dark), make_scene(1, n_regions=3).render(None, laser="off").image)
    _one_line_error(capsys, ["plan", str(dark), "--labels", str(lab), "--out", str(tmp / "p.json")], "no laser spot")


def test_unwritable_output_folder(capsys, files):
    tmp, img, lab, _ = files
    blocker = tmp / "file"
    blocker.write_text("x")
    _one_line_error(capsys, ["plan", str(img), "--labels", str(lab), "--start", "300,300",
                             "--out", str(blocker / "sub" / "p.json")], "cannot write")


def test_demo_runs_a_procedure_and_writes_its_files(tmp_path):
    assert main(["demo", "--out", str(tmp_path / "d"), "--regions", "2"]) == 0
    for name in ("metrics.json", "trajectory.csv", "plan.json", "labels.png", "overlay.png", "error.png"):
        assert (tmp_path / "d" / name).stat().st_size > 0
    metrics = json.loads((tmp_path / "d" / "metrics.json").read_text())
    assert metrics["completed"] and metrics["controller"] == "follow"


def test_simulate_and_bench_commands(tmp_path, capsys):
    assert main(["simulate", "--out", str(tmp_path / "s"), "--regions", "1", "--controller", "paper",
                 "--regions-from", "truth"]) == 0
    assert json.loads((tmp_path / "s" / "metrics.json").read_text())["pattern"] == "sinusoid"
    assert main(["bench", "--trials", "1", "--regions-from", "truth", "--out", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert "Table 1" in out and "paper" in out and "follow" in out
    assert (tmp_path / "b" / "bench.md").stat().st_size > 0
    _one_line_error(capsys, ["simulate", "--out", str(tmp_path / "x"), "--controller", "pid"], "unknown controller")


def test_simulate_rejects_an_unknown_look_before_it_starts(capsys, tmp_path):
    _one_line_error(capsys, ["simulate", "--out", str(tmp_path / "run"), "--look", "sepia"], "unknown look")
    _one_line_error(capsys, ["simulate", "--out", str(tmp_path / "run"), "--plan-start", "middle"],
                    "unknown plan start")
    _one_line_error(capsys, ["simulate", "--out", str(tmp_path / "run"), "--calibration-error", "15"],
                    "DEGREES,SCALE")
    _one_line_error(capsys, ["simulate", "--out", str(tmp_path / "run"), "--calibration-error", "15,0"],
                    "positive scale")
    assert not (tmp_path / "run").exists()
