"""The pages a user reads (README, docs/) say what the code does."""

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from lasersteer.io import TRAJECTORY_COLUMNS
from lasersteer.sim import SimConfig, simulate

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def run():
    return simulate(SimConfig(seed=3, n_regions=1, region_radius_px=(12.0, 14.0), regions_from="truth",
                              max_time_s=120.0))


def _documented(page: str) -> set[str]:
    spans = re.findall(r"`([^`]+)`", (ROOT / "docs" / page).read_text())
    return {w for span in spans for w in re.findall(r"[a-z0-9_]+", span)}


def test_every_metric_is_documented(run):
    missing = set(run.metrics) - _documented("metrics.md")
    assert not missing, f"docs/metrics.md lacks {sorted(missing)}"


def test_every_trajectory_column_is_documented():
    missing = set(TRAJECTORY_COLUMNS) - _documented("trajectory.md")
    assert not missing, f"docs/trajectory.md lacks {sorted(missing)}"


def test_every_plan_field_is_documented(run):
    d = json.loads(run.plan.to_json())
    keys = set(d) | set(d["regions"][0]) | set(d["segments"][0])
    missing = keys - _documented("plan.md")
    assert not missing, f"docs/plan.md lacks {sorted(missing)}"


def test_the_readme_example_needs_no_simulator_extra(tmp_path):
    # The README says its example runs on the core install: block the sim extra's packages.
    readme = (ROOT / "README.md").read_text()
    code = re.findall(r"```python\n(.*?)```", readme, re.S)[0]
    blocker = ("import sys\n"
               "class _Block:\n"
               "    def find_spec(self, name, path=None, target=None):\n"
               "        if name.split('.')[0] in ('roboticstoolbox', 'matplotlib', 'spatialmath'):\n"
               "            raise ImportError(name + ' is blocked')\n"
               "sys.meta_path.insert(0, _Block())\n")
    r = subprocess.run([sys.executable, "-c", blocker + code], cwd=tmp_path, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.startswith("True []")
