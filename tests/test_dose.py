"""The dose plan: a power share along every scan so that the residue is dosed evenly."""

import dataclasses
import json

import numpy as np
import pytest

from lasersteer import Plan, PlanFormatError, PlanningError, plan_power, plan_scan
from lasersteer.metrics import dose_map, dose_stats
from lasersteer.planning.dose import ideal_traversal, spot_irradiance
from lasersteer.sim.endoscope import make_scene


@pytest.fixture(scope="module")
def bare():
    # Scenes of the bench's generator, seeds the dose plan was not tuned on (tune: 200-209).
    out = []
    for seed in (301, 302):
        scene = make_scene(seed, n_regions=3, radius_px=(12.0, 22.0), spot_diameter_px=5.0)
        plan = plan_scan(labels=scene.labels, start=(384.0, 288.0), small_regions="treat", dose_plan=False)
        out.append((scene, plan))
    return out


def _uniform(plan, scene, profile="top-hat"):
    xy, laser, share = ideal_traversal(plan)
    dose = dose_map(xy, laser, scene.labels.shape, dt_s=0.04, spot_diameter_px=plan.spot_diameter_px,
                    mm_per_px=plan.mm_per_px, profile=profile, power_share=share)
    return dose_stats(dose, scene.labels > 0, plan.mm_per_px)


def test_the_dose_plan_evens_the_dose_a_perfect_spot_delivers(bare):
    profile = "top-hat"
    for scene, plan in bare:
        planned = plan_power(plan, profile=profile)
        # The geometry is the plan's own; only the scans carry a power profile, one share per point.
        for a, b in zip(plan.segments, planned.segments):
            assert np.array_equal(a.points, b.points) and a.kind == b.kind
            if b.kind == "scan" and len(b.points) > 1:
                assert b.power is not None and len(b.power) == len(b.points)
                assert b.power.min() >= 0.0 and b.power.max() <= 1.0
            else:
                assert b.power is None
        full, even = _uniform(plan, scene, profile), _uniform(planned, scene, profile)
        # Full power: ~68 % of the residue within +-25 % of the median (contour rings join and overlap).
        assert even.uniform_pct > full.uniform_pct + 6.0, (full.uniform_pct, even.uniform_pct)
        assert even.max_j_mm2 < full.max_j_mm2
        # A flat profile at the same mean is no better than full power: it is the shape that works.
        flat = dataclasses.replace(planned, segments=tuple(
            dataclasses.replace(s, power=np.full(len(s.power), float(np.mean(s.power)))) if s.power is not None else s
            for s in planned.segments))
        assert _uniform(flat, scene, profile).uniform_pct < even.uniform_pct - 5.0


def test_a_gaussian_spots_dose_plan_is_no_worse_than_full_power(bare):
    # A Gaussian spot (1/e² diameter d) gives the boundary pixels, 2.25 px off the outer pass, a
    # fifth of its peak: no power profile lifts them, and the plan must not make the rest worse.
    scene, plan = bare[0]
    full = _uniform(plan, scene, "gaussian")
    even = _uniform(plan_power(plan, profile="gaussian"), scene, "gaussian")
    assert even.uniform_pct >= full.uniform_pct - 1.0 and even.max_j_mm2 <= full.max_j_mm2 * 1.01


def test_plan_scan_plans_the_dose_by_default_and_the_file_carries_it(bare, tmp_path):
    scene, bare_plan = bare[0]
    plan = plan_scan(labels=scene.labels, start=(384.0, 288.0), small_regions="treat")
    assert all(s.power is not None for s in plan.segments if s.kind == "scan" and len(s.points) > 1)
    assert all(s.power is None for s in bare_plan.segments)
    text = plan.to_json()
    again = Plan.from_json(text)
    assert again.to_json() == text
    for a, b in zip(plan.segments, again.segments):
        assert (a.power is None) == (b.power is None)
        if a.power is not None:
            assert np.allclose(a.power, b.power, atol=5e-4)
    # A file without power profiles (an older plan, another tool's) reads as full power.
    assert all(s.power is None for s in Plan.from_json(bare_plan.to_json()).segments)


def test_a_bad_power_profile_in_a_plan_file_is_named():
    scene = make_scene(301, n_regions=2, radius_px=(12.0, 16.0), spot_diameter_px=5.0)
    good = plan_scan(labels=scene.labels, start=(384.0, 288.0), small_regions="treat").to_dict()
    i = next(k for k, s in enumerate(good["segments"]) if "power" in s)
    for change, match in ((lambda s: s["power"].__setitem__(0, 1.5), r"\[0, 1\]"),
                          (lambda s: s["power"].pop(), "one per point"),
                          (lambda s: s["power"].__setitem__(0, "x"), "one per point")):
        bad = json.loads(json.dumps(good))
        change(bad["segments"][i])
        with pytest.raises(PlanFormatError, match=match):
            Plan.from_dict(bad)
    bad = json.loads(json.dumps(good))
    bad["segments"][0]["power"] = [1.0] * len(bad["segments"][0]["points"])
    with pytest.raises(PlanFormatError, match="transit"):
        Plan.from_dict(bad)


def test_spot_profiles_carry_unit_power_and_unknown_ones_are_refused():
    g = np.arange(-6, 6.01, 0.05)
    x, y = np.meshgrid(g, g)
    for profile in ("top-hat", "gaussian"):
        total = spot_irradiance(np.hypot(x, y), 5.0, profile).sum() * 0.05 * 0.05
        assert total == pytest.approx(1.0, rel=0.02)
    with pytest.raises(PlanningError, match="spot profile"):
        spot_irradiance(np.zeros(1), 5.0, "donut")


def test_the_plan_overlay_shades_each_scan_by_its_planned_power(bare):
    from lasersteer.figures import MAGENTA, draw_plan, power_colour

    scene, plan = bare[0]
    assert power_colour(1.0) == MAGENTA and sum(power_colour(0.0)) < 0.5 * sum(MAGENTA)

    def with_power(share):
        return dataclasses.replace(plan, segments=tuple(
            dataclasses.replace(s, power=np.full(len(s.points), share)) if s.kind == "scan" and len(s.points) > 1
            else s for s in plan.segments))

    def magenta_level(img):
        # The scans' own pixels: red and blue high and equal-ish, green low (a magenta shade).
        b, g, r = (img[..., i].astype(int) for i in range(3))
        m = (g < 40) & (np.abs(b - r) < 30) & (b > 40)
        return b[m].mean(), m.sum()

    dark = np.zeros(scene.labels.shape + (3,), np.uint8)
    full_level, n_full = magenta_level(draw_plan(plan, dark))
    low_level, n_low = magenta_level(draw_plan(with_power(0.2), dark))
    # The same path, fainter where the laser is turned down; a broken shading (colour ignoring
    # the power) draws both alike.
    assert n_low > 0.5 * n_full
    assert low_level < 0.7 * full_level, (low_level, full_level)
