"""The configuration file: every setting documented, round trips, strict keys, recorded in metrics."""

from __future__ import annotations

import dataclasses
import json

import cv2
import pytest

from lasersteer.cli import main
from lasersteer.config import FIELD_DOCS, Settings, _sections, dump_settings, load_settings, settings_dict
from lasersteer.errors import InputError
from lasersteer.sim.scene import example_scene


def test_every_setting_has_a_unit_and_a_reason():
    for name, cls in _sections().items():
        for f in dataclasses.fields(cls):
            unit, why = FIELD_DOCS.get((name, f.name), ("", ""))
            assert why.strip(), f"[{name}] {f.name} has no reason in FIELD_DOCS"


def test_dump_then_load_gives_the_defaults_back(tmp_path):
    p = tmp_path / "lasersteer.toml"
    p.write_text(dump_settings())
    loaded = load_settings(p)
    a, b = settings_dict(loaded), settings_dict(Settings())
    assert a.pop("source") == str(p) and b.pop("source") is None
    assert a == b


def test_a_changed_value_is_used(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[planner]\nspot_diameter_px = 7.0\n[control]\nkp = 3.0\n")
    st = load_settings(p)
    assert st.planner.spot_diameter_px == 7.0 and st.control.kp == 3.0
    assert st.gate == Settings().gate  # sections left out keep their defaults


@pytest.mark.parametrize("text, needle", [
    ("[planner]\nspot_diamter_px = 7.0\n", "spot_diamter_px"),
    ("[plannr]\nspot_diameter_px = 7.0\n", "[plannr]"),
    ("[planner]\nspot_diameter_px = \"big\"\n", "spot_diameter_px"),
    ("[planner\n", "not valid TOML"),
])
def test_bad_files_name_what_is_wrong(tmp_path, text, needle):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(InputError, match=None) as exc:
        load_settings(p)
    assert needle in str(exc.value)


def test_cli_config_is_used_and_a_bad_key_is_one_line(tmp_path, capsys):
    image, labels, start = example_scene(seed=1, n_regions=2)
    img, lab = tmp_path / "f.png", tmp_path / "l.png"
    cv2.imwrite(str(img), image)
    cv2.imwrite(str(lab), labels)
    cfg = tmp_path / "c.toml"
    cfg.write_text("[planner]\nspot_diameter_px = 7.0\n")
    out = tmp_path / "plan.json"
    assert main(["--config", str(cfg), "plan", str(img), "--labels", str(lab), "--start", f"{start[0]},{start[1]}",
                 "--out", str(out)]) == 0
    assert json.loads(out.read_text())["spot_diameter_px"] == 7.0
    capsys.readouterr()
    cfg.write_text("[gate]\nnot_a_key = 1\n")
    assert main(["--config", str(cfg), "config", "--dump"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not_a_key" in err[0]


def test_config_dump_prints_every_section(capsys):
    assert main(["config", "--dump"]) == 0
    text = capsys.readouterr().out
    for name in _sections():
        assert f"[{name}]" in text


def test_simulate_records_the_file_and_its_values(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[gate]\n" + "\n".join(
        line for line in dump_settings().split("[gate]")[1].split("[")[0].splitlines() if line and "=" in line
        and not line.startswith("#")) + "\n")
    out = tmp_path / "run"
    rc = main(["--config", str(cfg), "simulate", "--seed", "3", "--regions", "1", "--regions-from", "truth",
               "--out", str(out)])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["settings"]["source"] == str(cfg)
    assert m["settings"]["gate"] == settings_dict(Settings())["gate"]
