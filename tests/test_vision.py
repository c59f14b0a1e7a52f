import time

import cv2
import numpy as np
import pytest

from lasersteer import ImageError, Tracker, detect_regions, detect_spot
from lasersteer.sim.endoscope import make_scene
from lasersteer.vision.detect import DetectorConfig, find_spot, region_mask
from lasersteer.vision.evaluate import match_regions, regions_to_labels


CLASSIC = DetectorConfig(method="classic")


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_classic_regions_are_found_with_good_iou_and_no_false_region(seed):
    scene = make_scene(seed, n_regions=5)
    frame = scene.render(None, laser="off")
    found = detect_regions(frame.image, CLASSIC)
    m = match_regions(regions_to_labels(found, frame.labels.shape), frame.labels)
    assert m.recall >= 0.8
    assert m.false_positives == 0
    assert np.mean(m.ious) >= 0.85


def test_pale_pink_residues_are_found():
    # Seed 107's residues 1 and 3 are only ~0.105 whiter than the mucosa; a 0.12 seed margin
    # missed both (recall 0.5).
    scene = make_scene(107, n_regions=4, radius_px=(10.0, 24.0))
    frame = scene.render((384, 288), laser="aim")
    m = match_regions(regions_to_labels(detect_regions(frame.image, CLASSIC), frame.labels.shape), frame.labels)
    assert m.recall == 1.0 and m.false_positives == 0


def test_detected_outlines_do_not_overshoot_the_residues():
    # The laser trusts the outline: it must not reach out over healthy tissue. (Before the
    # outline refinement worked, ~7 % of detected pixels lay outside the residues.)
    import cv2

    outside = inside = 0
    for seed in (3000, 3001, 3002):
        scene = make_scene(seed, n_regions=4, radius_px=(10.0, 24.0))
        mask = region_mask(scene.render((384, 288), laser="aim").image, CLASSIC)
        truth = scene.labels > 0
        far = cv2.distanceTransform((~truth).astype(np.uint8), cv2.DIST_L2, 5) > 1.5
        assert (mask & far).sum() <= 5
        outside += (mask & ~truth).sum()
        inside += (mask & truth).sum()
    assert outside <= 0.02 * inside


def test_glints_alone_never_become_regions():
    for seed in range(4):
        scene = make_scene(seed, n_regions=0, n_glints=40)
        frame = scene.render(None, laser="off")
        assert frame.glints.any()
        assert detect_regions(frame.image) == []
        assert detect_regions(frame.image, CLASSIC) == []
        assert not region_mask(frame.image).any()


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 6])
def test_classic_cords_and_lit_rims_are_not_residues(seed):
    # Whitish cords (a nerve, a ridge) and the lit rim of a dark recess pass the colour cues;
    # only their shape (long and narrow) tells them from residues. Seeds 4 and 6: a rim that
    # only the refined outline shows as one (the shape checks run after the refinement too).
    scene = make_scene(seed, n_regions=2, n_confusers=5)
    frame = scene.render(None, laser="off")
    assert scene.confusers.sum() > 1000
    found = detect_regions(frame.image, CLASSIC)
    m = match_regions(regions_to_labels(found, frame.labels.shape), frame.labels)
    assert m.recall == 1.0 and m.false_positives == 0
    unfiltered = detect_regions(frame.image, DetectorConfig(method="classic", max_elongation=float("inf")))
    assert len(unfiltered) > len(found)


def test_confusers_leave_the_rest_of_the_scene_as_it_was():
    plain, busy = make_scene(11, n_regions=3), make_scene(11, n_regions=3, n_confusers=4)
    assert plain.confusers is None and busy.confusers.any()
    assert np.array_equal(plain.labels, busy.labels) and np.array_equal(plain.glints, busy.glints)
    assert not (busy.confusers & (busy.labels > 0)).any()


@pytest.mark.parametrize("laser", ["aim", "surgical"])
def test_spot_is_found_to_sub_pixel_precision(laser):
    rng = np.random.default_rng(5)
    errors = []
    for seed in range(6):
        scene = make_scene(seed, n_regions=4)
        ys, xs = np.nonzero(scene.fov & ~scene.glints)
        for _ in range(3):
            i = rng.integers(len(xs))
            true = (xs[i] + rng.uniform(-0.5, 0.5), ys[i] + rng.uniform(-0.5, 0.5))
            frame = scene.render(true, laser=laser, rng=rng)
            found = detect_spot(frame.image)
            assert found is not None
            errors.append(np.hypot(found[0] - true[0], found[1] - true[1]))
            near = detect_spot(frame.image, near=(true[0] + 10, true[1] - 7))
            assert near is not None and np.hypot(near[0] - found[0], near[1] - found[1]) < 0.05
    assert np.sqrt(np.mean(np.square(errors))) <= 0.3


def test_no_spot_gives_none():
    for seed in range(5):
        frame = make_scene(seed).render(None, laser="off", rng=np.random.default_rng(seed))
        assert detect_spot(frame.image) is None


@pytest.mark.parametrize("laser", ["aim", "surgical"])
def test_a_spot_partly_behind_a_glint_is_measured_right_or_flagged(laser):
    # A glint clips every pixel it covers, the spot's too: what is left of a spot half behind a
    # streak is a crescent, whose centroid lies off (2-2.6 px on family member 4180: false
    # actuation alarms). Either a round profile fits what is left, or the measurement says it is
    # partial (the steering then takes no evidence from it). Unflagged, aim spots were up to
    # 1.13 px off here.
    rng = np.random.default_rng(3)
    errors, seen = [], 0
    for seed in range(6):
        scene = make_scene(seed, n_regions=2, n_glints=40)
        base = scene.render(None, laser="off", rng=rng).image
        n, lab, st, _ = cv2.connectedComponentsWithStats(scene.glints.astype(np.uint8))
        for i in range(1, n):
            w, h, area = st[i, 2], st[i, 3], st[i, 4]
            if area < 20 or max(w, h) < 2.5 * min(w, h):
                continue  # streaks only
            ys, xs = np.nonzero(lab == i)
            for j in range(0, len(xs), max(1, len(xs) // 8)):
                true = (xs[j] + rng.uniform(-0.5, 0.5), ys[j] + rng.uniform(-0.5, 0.5))
                img = base.copy()
                scene.draw_spot(img, true, laser)
                m = find_spot(img, near=(true[0] + 2, true[1] - 1))
                seen += 1
                if m is not None and not m.partial:
                    errors.append(np.hypot(m.xy[0] - true[0], m.xy[1] - true[1]))
    assert seen > 300
    assert max(errors) <= 0.8
    assert len(errors) >= 0.3 * seen  # not by flagging every spot on a glint


@pytest.mark.parametrize("background", [False, True])
def test_tracking_keeps_ids_and_follows_motion(background):
    scene = make_scene(2, n_regions=5)
    first = scene.render((300.0, 300.0))
    tracker = Tracker(first.image, config=CLASSIC, background=background)
    ids = [r.id for r in tracker.update(first.image).regions]
    assert len(ids) == 5
    start = {r.id: r.contour.mean(axis=0) for r in tracker.update(first.image).regions}
    rng = np.random.default_rng(0)
    for i in range(1, 41):
        offset = (0.5 * i, -0.25 * i)
        spot = (300.0 + 0.8 * i, 300.0 + 0.3 * i)
        state = tracker.update(scene.render(spot, offset_px=offset, rng=rng).image)
        assert state.spot is not None and np.hypot(state.spot[0] - spot[0], state.spot[1] - spot[1]) < 0.5
    assert [r.id for r in state.regions] == ids
    for r in state.regions:
        moved = r.contour.mean(axis=0) - start[r.id]
        assert not r.lost
        assert np.hypot(*(moved - np.array(offset))) < 2.0


def test_background_tracker_never_runs_csrt_in_the_frame(monkeypatch):
    # A CSRT call costs 10-25 ms: in a live loop (background=True) none may run on the thread
    # that answers the frame, or that frame misses its period.
    import threading

    import lasersteer.vision.track as track

    calls = []

    class Spy:
        def __init__(self):
            self.inner = track.cv2.TrackerCSRT_create()

        def init(self, frame, box):
            calls.append(("init", threading.current_thread()))
            return self.inner.init(frame, box)

        def update(self, frame):
            calls.append(("update", threading.current_thread()))
            return self.inner.update(frame)

    monkeypatch.setattr(track, "_csrt", Spy)
    scene = make_scene(2, n_regions=3)
    first = scene.render(None)
    tracker = Tracker(first.image, config=CLASSIC, background=True, region_every=1)
    start = {r.id: r.contour.mean(axis=0) for r in tracker.update(first.image).regions}
    for i in range(1, 13):
        state = tracker.update(scene.render(None, offset_px=(0.3 * i, 0.0)).image)
        time.sleep(0.03)  # a frame period: the worker's jobs finish and are taken up
    assert {kind for kind, _ in calls} == {"init", "update"}
    assert all(thread is not threading.main_thread() for _, thread in calls)
    assert sum(np.any(t.shift_at_update != 0) for t in tracker._tracks) >= 2  # their results were taken up
    for r in state.regions:
        assert not r.lost
        assert np.hypot(*(r.contour.mean(axis=0) - start[r.id] - (3.6, 0.0))) < 1.5


def test_background_detection_runs_in_a_process_of_its_own_at_a_lower_priority():
    # In a thread, a detection's Python code held the interpreter lock while a frame waited for
    # its answer; a process of lower priority leaves the answering loop the CPU when it needs it.
    import os

    from lasersteer.vision.track import DETECTION_NICE, detection_pool

    pool = detection_pool()
    try:
        pid = pool.submit(os.getpid).result(timeout=60)
        nice = pool.submit(os.nice, 0).result(timeout=60)
    finally:
        pool.shutdown()
    assert pid != os.getpid()
    assert nice >= min(os.nice(0) + DETECTION_NICE, 19)
    scene = make_scene(2, n_regions=3)
    first = scene.render((300.0, 300.0))
    tracker = Tracker(first.image, config=CLASSIC, background=True)
    assert tracker._detector_pool.submit(os.getpid).result(timeout=60) != os.getpid()  # the tracker's uses one


def test_a_red_aiming_beam_is_found_and_the_tracker_keeps_its_colour():
    # The spot search must not know the simulator's green: many surgical lasers aim red.
    from lasersteer.errors import InputError

    rng = np.random.default_rng(5)
    found = {"auto": 0, "green": 0}
    errors = []
    for k in range(20):
        scene = make_scene(4000 + k, n_regions=3, aim_colour="red")
        ys, xs = np.nonzero(scene.fov & ~scene.glints)
        i = rng.integers(len(xs))
        true = (xs[i] + 0.3, ys[i] - 0.2)
        image = scene.render(true, laser="aim", rng=rng).image
        for colour in found:
            m = find_spot(image, None, 5.0, DetectorConfig(spot_colour=colour))
            if m is not None and colour == "auto":
                assert m.colour == "red"
                errors.append(np.hypot(m.xy[0] - true[0], m.xy[1] - true[1]))
            found[colour] += m is not None
    assert found["green"] == 0  # the green-only search the project had is blind to it
    assert found["auto"] >= 17 and max(errors) < 1.0
    scene = make_scene(2, n_regions=3, aim_colour="red")
    tracker = Tracker(scene.render((300.0, 300.0)).image, config=CLASSIC)
    state = tracker.update(scene.render((300.0, 300.0)).image)
    assert state.spot is not None and np.hypot(state.spot[0] - 300.0, state.spot[1] - 300.0) < 0.5
    assert tracker.spot_tracker.config.spot_colour == "red"
    with pytest.raises(InputError):
        DetectorConfig(spot_colour="purple")


def test_tracker_recovers_a_lost_region_by_redetection():
    scene = make_scene(4, n_regions=3)
    frame = scene.render(None)
    tracker = Tracker(frame.image, redetect_every=1, config=CLASSIC)
    tracker._tracks[0].lost = True  # as if CSRT had reported failure
    state = tracker.update(frame.image)
    assert not any(r.lost for r in state.regions)
    assert [r.id for r in state.regions] == [1, 2, 3]


@pytest.mark.parametrize("bad, match", [
    (np.zeros((40, 40), np.uint8), "grey"),
    (np.zeros((40, 40, 3), np.int32), "dtype"),
    (np.zeros((0, 0, 3), np.uint8), "empty"),
    (np.full((8, 8, 3), np.nan, np.float32), "dtype"),
    ("frame.png", "numpy array"),
])
def test_bad_frames_raise_a_clear_error(bad, match):
    with pytest.raises(ImageError, match=match):
        detect_regions(bad)
    with pytest.raises(ImageError):
        detect_spot(bad)


def test_tracker_rejects_bad_frames():
    with pytest.raises(ImageError):
        Tracker(np.zeros((10, 10), np.uint8), regions=[])


def test_scenes_are_reproducible():
    a = make_scene(9).render((200.5, 300.25), rng=np.random.default_rng(1)).image
    b = make_scene(9).render((200.5, 300.25), rng=np.random.default_rng(1)).image
    assert np.array_equal(a, b)


# -- the learned detector -----------------------------------------------------------------------

@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_learned_detector_finds_residues_and_no_glint(seed):
    scene = make_scene(seed, n_regions=5)
    frame = scene.render(None, laser="off")
    found = detect_regions(frame.image)
    m = match_regions(regions_to_labels(found, frame.labels.shape), frame.labels)
    assert m.recall >= 0.6 and m.false_positives <= 1
    assert np.mean(m.ious) >= 0.8
    assert all(r.score is not None and 0.6 <= r.score <= 1.0 for r in found)


def test_learned_detector_generalises_where_the_rules_do_not():
    """Randomised views the detector never saw (HELD_OUT_RANGES): the rules, tuned on one look,
    raise false regions by the dozen; the learned detector hardly any."""
    from lasersteer.sim.randomize import HELD_OUT_RANGES, random_view

    fp = {"learned": 0, "classic": 0}
    rec = {"learned": [], "classic": []}
    for k in range(4):
        v = random_view(6100 + k, HELD_OUT_RANGES)
        for method in fp:
            found = detect_regions(v.image, DetectorConfig(method=method))
            m = match_regions(regions_to_labels(found, v.labels.shape), v.labels)
            fp[method] += m.false_positives
            rec[method].append(m.recall)
    assert fp["learned"] <= 2 and fp["classic"] >= 5 * max(fp["learned"], 1)
    assert np.mean(rec["learned"]) >= np.mean(rec["classic"])


def test_a_white_residue_that_strong_light_saturates_is_still_found():
    """A glint saturates every channel, and so does a white residue under strong light: the
    saturation alone must not drop it where the second stage is sure (before: 3 of 11 found)."""
    from lasersteer.sim.randomize import BRIGHT_RANGES as bright, random_view

    found = {"default": 0, "saturation drops": 0}
    n_true = false = 0
    for seed in (8500, 8501, 8503, 8509, 8511):
        v = random_view(seed, bright)
        for name, config in (("default", DetectorConfig()), ("saturation drops", DetectorConfig(sure_score=1.01))):
            m = match_regions(regions_to_labels(detect_regions(v.image, config), v.labels.shape), v.labels)
            found[name] += len(m.ious)
            false += m.false_positives if name == "default" else 0
        n_true += int(v.labels.max())
    assert found["default"] >= 9 and found["saturation drops"] <= 4, (found, n_true)
    assert false == 0


def test_softened_views_blur_after_clipping_and_leave_every_other_range_as_it_was():
    """``ViewRanges.soft`` blurs after the sensor clipped the frame (glints lose their saturated
    cores, as another renderer's post-blur makes them); at 0 it draws nothing, so the benchmark
    sets drawn before the field existed are unchanged."""
    from dataclasses import replace

    from lasersteer.sim.randomize import SOFT_RANGES, TRAIN_RANGES, random_view

    for seed in (5, 6):
        plain = random_view(seed, TRAIN_RANGES)
        assert np.array_equal(plain.image, random_view(seed, replace(TRAIN_RANGES, soft_sigma_px=(4.0, 5.0))).image)
        soft = random_view(seed, SOFT_RANGES)
        assert np.array_equal(plain.labels, soft.labels)
        assert plain.glints.sum() > 100
        peak = [v.image.max(axis=2)[plain.glints].astype(float).mean() for v in (plain, soft)]
        assert peak[1] < peak[0] - 20  # glints spread into the tissue round them: their peaks fall


def test_a_residue_against_an_instrument_is_kept_and_the_instrument_stays_keep_out():
    """The instrument mask is grown into the edge of a residue right against it; where the second
    stage is sure, the residue is planned, but never on the instrument (seed 8005: before, the
    578 px residue was dropped as "on an instrument")."""
    from lasersteer.pipeline import plan_with_detection
    from lasersteer.sim.randomize import random_view

    v = random_view(8005)
    plan, det = plan_with_detection(v.image, start=(50.0, 50.0))
    strict, _ = plan_with_detection(v.image, start=(50.0, 50.0), detector_config=DetectorConfig(sure_score=1.01))
    beside = [c for c in det.candidates if c.kept and abs(c.area_px - 578) < 60]
    assert beside and len(plan.regions) == len(strict.regions) + 1
    # Every scan point lies off the true instrument, and the spot's disc (radius 2.5 px) off every
    # detected instrument pixel by half a pixel more. (Without the keep-out the nearest scan
    # point here comes within 2.0 px of the instrument; with it, 4.5 px.)
    from scipy.spatial import cKDTree

    ys, xs = np.nonzero(det.instruments)
    nearest = cKDTree(np.c_[xs, ys])
    scans = [seg for seg in plan.segments if seg.kind == "scan"]
    assert scans
    for seg in scans:
        xy = np.round(seg.points).astype(int)
        assert not v.tools[xy[:, 1], xy[:, 0]].any()
        assert nearest.query(seg.points)[0].min() >= 3.0


def test_a_frame_of_another_size_is_judged_at_the_size_the_detector_learnt():
    """The detector's sizes are pixels of its training frames: judged as they are, 1536x1152 views
    raise false regions by the handful and 384x288 views lose residues."""
    from lasersteer.sim.randomize import random_view
    from lasersteer.vision.residues import detect, work_scale

    as_is = DetectorConfig(work_area_px=(1.0, 1e9))
    assert work_scale((576, 768)) == 1.0 and work_scale((512, 512)) == 1.0
    assert work_scale((1152, 1536)) == pytest.approx(0.5) and work_scale((1152, 1536), as_is) == 1.0
    false = {"default": 0, "as is": 0}
    found = {"default": 0, "as is": 0}
    for seed, f in ((8001, 2.0), (8003, 2.0), (8006, 0.5), (8007, 0.5)):
        v = random_view(seed)
        h, w = v.labels.shape
        size = (int(w * f), int(h * f))
        img = cv2.resize(v.image, size, interpolation=cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR)
        lab = cv2.resize(v.labels, size, interpolation=cv2.INTER_NEAREST)
        for name, config in (("default", DetectorConfig()), ("as is", as_is)):
            d = detect(img, config)
            assert d.instruments.shape == lab.shape and d.residue_probability.shape == lab.shape
            m = match_regions(regions_to_labels(d.regions, lab.shape), lab)
            false[name] += m.false_positives
            found[name] += len(m.ious)
    assert false["default"] == 0 and false["as is"] >= 10, false
    assert found["default"] >= found["as is"] + 2, found


def test_instruments_become_keep_out_and_are_never_planned_on():
    from lasersteer.pipeline import plan_with_detection
    from lasersteer.sim.randomize import TRAIN_RANGES, ViewRanges, random_view
    import dataclasses

    ranges = dataclasses.replace(TRAIN_RANGES, tools=(2, 2), tube=1.0, n_regions=(3, 3))
    for k in range(3):
        v = random_view(7000 + k, ranges)
        try:
            plan, det = plan_with_detection(v.image, start=(384.0, 288.0), small_regions="treat")
        except Exception:
            continue  # a view where the instruments cover every residue
        assert det.instruments.any()
        iou = (det.instruments & v.tools).sum() / max((det.instruments | v.tools).sum(), 1)
        assert iou >= 0.5
        assert plan.no_fire is not None
        import shapely

        for seg in plan.segments:
            if seg.kind == "scan":
                assert not shapely.intersects_xy(plan.no_fire, seg.points[:, 0], seg.points[:, 1]).any()
                px = np.round(seg.points).astype(int)
                assert not v.tools[px[:, 1], px[:, 0]].any()


def test_candidates_carry_scores_and_reasons_and_the_review_picture_shows_them():
    from lasersteer.figures import review_picture
    from lasersteer.vision.residues import detect

    scene = make_scene(3, n_regions=3, n_confusers=3)
    image = scene.render(None, laser="off").image
    d = detect(image)
    assert d.candidates and any(c.kept for c in d.candidates)
    for c in d.candidates:
        assert 0.0 <= c.score <= 1.0 and c.reason
        assert c.kept == (c.reason == "kept")
    strict = detect(image, min_confidence=0.995)
    dropped = [c for c in strict.candidates if not c.kept]
    assert len(strict.regions) < len(d.regions) and any(c.reason.startswith("score") for c in dropped)
    pic = review_picture(image, strict)
    assert pic.shape == (1152, 1536, 3) and pic.std() > 10


def test_a_model_file_round_trips_and_bad_ones_are_named(tmp_path):
    from lasersteer.vision.learned import default_model, load_model

    m = default_model()
    p = m.save(tmp_path / "m.npz")
    again = load_model(p)
    img = make_scene(1, n_regions=2).render(None, laser="off").image
    assert np.allclose(again.probabilities(img), m.probabilities(img), atol=1e-5)
    (tmp_path / "bad.npz").write_bytes(b"not a model")
    with pytest.raises(ImageError.__mro__[1], match="not a lasersteer detector model"):
        load_model(tmp_path / "bad.npz")
    with pytest.raises(ImageError.__mro__[1], match="not found"):
        load_model(tmp_path / "missing.npz")


def test_a_squashed_second_stage_bounds_what_one_feature_can_do_and_round_trips(tmp_path):
    """With ``squash`` c, a feature however far outside what the second stage learnt from moves
    the logit by at most c * |w| (a linear stage's unbounded extrapolation cost a textured residue
    on the bench, 2026-12-18); the file keeps it; a stage fitted on fewer features (the shipped
    U-Net's, made before the last two were added) reads the first ones."""
    from dataclasses import replace

    from lasersteer.vision.learned import candidate_scores, default_model, load_model
    from lasersteer.vision.residues import CANDIDATE_FEATURES

    nf = len(CANDIDATE_FEATURES)
    m, sc, w, b = np.zeros(nf), np.ones(nf), np.zeros(nf), 1.0
    w[8] = -2.0
    far = np.zeros((1, nf))
    far[0, 8] = 50.0  # 50 standard deviations out
    logit = lambda cand: float(np.log(1 / candidate_scores(cand, far)[0] - 1) * -1)  # noqa: E731
    assert logit((m, sc, w, b)) == pytest.approx(1.0 - 100.0)
    assert logit((m, sc, w, b, 2.0)) >= 1.0 - 2.0 * 2.0 - 1e-9
    near = np.zeros((1, nf))
    near[0, 8] = 0.1  # inside, the squash is nearly the identity
    assert candidate_scores((m, sc, w, b, 2.0), near)[0] == pytest.approx(candidate_scores((m, sc, w, b), near)[0],
                                                                            abs=1e-3)
    model = default_model()
    squashed = replace(model, candidate=(m, sc, w, b, 2.0))
    again = load_model(squashed.save(tmp_path / "sq.npz"))
    assert len(again.candidate) == 5 and again.candidate[4] == 2.0
    assert again.candidate_scores(far)[0] == pytest.approx(squashed.candidate_scores(far)[0])
    short = (m[:13], sc[:13], w[:13], b)
    rows = np.random.default_rng(0).normal(size=(4, nf))
    assert np.allclose(candidate_scores(short, rows), candidate_scores(short, rows[:, :13]))


def test_a_candidates_variation_splits_into_along_and_across_its_depth():
    """A smooth bump (a glint blurred after clipping) varies along the distance to its edge; a
    mottled disc of the same spread varies across it."""
    from lasersteer.vision.residues import _depth_split

    yy, xx = np.mgrid[-20:21, -20:21]
    r = np.hypot(xx, yy)
    own = r <= 18
    depth = cv2.distanceTransform(own.astype(np.uint8), cv2.DIST_L2, 3)[own]
    bump = (0.4 + 0.5 * np.exp(-(r / 9.0) ** 2))[own]
    mottled = 0.6 + np.random.default_rng(1).normal(0, 0.08, own.shape)[own]
    along, across = _depth_split(bump, depth)
    assert along > 5 * across and along > 0.1
    along, across = _depth_split(mottled, depth)
    assert across > 5 * along and across > 0.1
    assert _depth_split(np.full(50, 0.7), np.arange(50.0)) == (0.0, 0.0)


def test_a_glint_streak_across_a_candidate_is_not_read_as_its_texture():
    """Fault-matrix seed 2: a glint streak across a residue made its "texture inside" 0.15 (three
    times a residue's) and the second stage dropped it. The light's glint is not the tissue's
    texture: a candidate's colour, brightness and texture are read off its other pixels."""
    from lasersteer.vision.residues import CANDIDATE_FEATURES, candidate_features

    rng = np.random.default_rng(0)
    img = np.empty((120, 160, 3), np.uint8)
    img[:] = (110, 120, 200)  # pink mucosa (BGR)
    yy, xx = np.mgrid[:120, :160]
    blob = np.hypot(xx - 80, yy - 60) <= 22
    img[blob] = (185, 190, 205)  # a whitish residue
    img = np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
    streaked = img.copy()
    cv2.line(streaked, (70, 35), (92, 85), (255, 255, 255), 3)  # a saturated glint streak across it
    n, lab, stats, _ = cv2.connectedComponentsWithStats(blob.astype(np.uint8))
    p_res, p_ins = blob.astype(np.float32), np.zeros(blob.shape, np.float32)
    plain, across = (candidate_features(im, lab, stats, p_res, p_ins)[1] for im in (img, streaked))
    names = list(CANDIDATE_FEATURES)
    assert across[names.index("glint share")] > 0.05  # the streak is there, and seen as glint
    for name in ("texture inside", "whiteness contrast to ring", "brightness to ring",
                 "variation inside along the depth", "variation inside across the depth"):
        i = names.index(name)
        assert abs(across[i] - plain[i]) <= 0.25 * abs(plain[i]) + 0.01, (name, plain[i], across[i])


def test_train_detector_command_trains_a_usable_model(tmp_path):
    import cv2

    from lasersteer.cli import main
    from lasersteer.sim.randomize import random_view

    (tmp_path / "img").mkdir()
    (tmp_path / "ann").mkdir()
    for k in range(3):
        v = random_view(8000 + k)
        cv2.imwrite(str(tmp_path / "img" / f"{k}.png"), v.image)
        lab = np.where(v.labels > 0, 4, np.where(v.tools, 5, 1)).astype(np.uint8)
        cv2.imwrite(str(tmp_path / "ann" / f"{k}.png"), lab)
    out = tmp_path / "model.npz"
    assert main(["train-detector", "--images", str(tmp_path / "img"), "--masks", str(tmp_path / "ann"),
                 "--synthetic", "4", "--out", str(out)]) == 0
    assert out.stat().st_size < 3_000_000
    scene = make_scene(2, n_regions=3)
    frame = scene.render((384.0, 288.0), laser="aim")
    assert main(["plan", str(_png(tmp_path, frame.image)), "--detector", str(out), "--out",
                 str(tmp_path / "plan.json"), "--min-confidence", "0.0", "--small-regions", "treat"]) in (0, 2)


def _png(folder, image):
    import cv2

    p = folder / "frame.png"
    cv2.imwrite(str(p), image)
    return p


def test_a_glint_across_a_residue_edge_does_not_pull_the_outline_onto_healthy_tissue():
    # Bench seed 102: a glint streak crosses a residue's edge; the edge refinement followed it and
    # the detected outline bulged 3 px over healthy tissue, where the gate then let the laser burn.
    from lasersteer.regions import rasterise_region
    from lasersteer.sim.endoscope import make_scene
    from lasersteer.vision import detect_regions

    scene = make_scene(102, n_regions=5, radius_px=(10.0, 24.0), keep_clear_xy=(384.0, 288.0), keep_clear_px=40.0)
    frame = scene.render((384.0, 288.0), laser="aim", rng=np.random.default_rng(102 + 7919))
    truth = scene.labels > 0
    det = np.zeros_like(truth)
    for r in detect_regions(frame.image):
        det |= rasterise_region(r.contour, r.holes, truth.shape) > 0
    beyond = cv2.distanceTransform((~truth).astype(np.uint8), cv2.DIST_L2, 5)
    assert (det & (beyond > 2.0)).sum() == 0
    assert (det & truth).sum() > 0.9 * truth.sum()


# -- the convolutional detector (onnxruntime) ---------------------------------------------------

def test_the_cnn_input_does_not_see_the_light_colour_or_the_exposure():
    # Another camera's white balance and exposure scale each channel: the network's input (log
    # ratio to each channel's median over the lit view) must not change with them.
    from lasersteer.vision.cnn import cnn_input

    img = make_scene(4, n_regions=3).render(None, laser="off").image
    warm = np.clip(img.astype(np.float32) * np.array([0.7, 0.9, 1.1]), 0, 255).astype(np.uint8)
    a, b = cnn_input(img), cnn_input(warm)
    lit = (a[3] > 0.5) & (b[3] > 0.5) & (img.max(axis=2)[::2, ::2][: a.shape[1], : a.shape[2]] < 230)
    assert np.median(np.abs(a[:3, lit] - b[:3, lit])) < 0.03
    raw = np.median(np.abs(np.log(warm[::2, ::2].astype(np.float32) + 1) - np.log(img[::2, ::2].astype(np.float32) + 1)))
    assert raw > 0.09  # the raw colours did change


@pytest.mark.parametrize("seed", [0, 1])
def test_the_cnn_detector_finds_residues_in_views_it_never_saw(seed):
    from lasersteer.sim.randomize import HELD_OUT_RANGES, random_view

    v = random_view(6200 + seed, HELD_OUT_RANGES)
    found = detect_regions(v.image, DetectorConfig(method="cnn"))
    m = match_regions(regions_to_labels(found, v.labels.shape), v.labels)
    assert m.recall >= 0.6 and m.false_positives <= 1
    assert all(r.score is not None for r in found)


def test_the_cnn_run_in_windows_round_candidates_equals_the_whole_frame_there():
    # The veto runs the U-Net only round the candidates it must judge, each window with the
    # network's measured reach round it: inside the boxes the map must be the whole frame's (with
    # 8 px of margin instead, a candidate's mean probability was off by up to 0.32 on 45 frames;
    # a third of the reach fails this test).
    from lasersteer.vision.cnn import default_cnn

    m = default_cnn()
    assert 20 <= m.reach_px < 128  # measured by an impulse; the shipped U-Net's is 53 px
    img = make_scene(3, n_regions=4).render(None, laser="off").image
    full = m.probabilities(img)
    boxes = [(100, 120, 40, 30), (610, 500, 60, 60)]  # the second one reaches the frame's corner
    part = m.probabilities(img, boxes=boxes)
    inside = np.zeros(img.shape[:2], bool)
    for x, y, w, h in boxes:
        inside[y:y + h, x:x + w] = True
    assert np.abs(part[inside] - full[inside]).max() < 1e-4
    assert not part[:100, 300:500].any()  # not run far from every box
    # Two windows that overlap a little stay two (their bounding window would run twice the
    # pixels): the map is the whole frame's inside both boxes, and the off-diagonal corner of
    # their bounding box is not run.
    near = [(100, 100, 30, 30), (300, 300, 30, 30)]
    part = m.probabilities(img, boxes=near)
    inside = np.zeros(img.shape[:2], bool)
    for x, y, w, h in near:
        inside[y:y + h, x:x + w] = True
    assert np.abs(part[inside] - full[inside]).max() < 1e-4
    assert not part[20:60, 380:440].any() and not part[380:440, 20:60].any()
    # Windows that would cover most of the frame: the whole frame runs instead.
    many = [(x, y, 30, 30) for x in range(40, 740, 140) for y in range(40, 560, 140)]
    assert np.allclose(m.probabilities(img, boxes=many), full, atol=1e-6)


def test_a_cnn_model_file_round_trips_and_a_bad_one_is_named(tmp_path):
    from lasersteer.errors import InputError
    from lasersteer.vision.cnn import default_cnn
    from lasersteer.vision.learned import load_model

    m = default_cnn()
    assert m.info.get("train_sequences") and m.candidate is not None
    pytest.importorskip("onnx")
    again = load_model(m.save(tmp_path / "m.onnx"))
    img = make_scene(1, n_regions=2).render(None, laser="off").image
    assert np.allclose(again.probabilities(img), m.probabilities(img), atol=1e-5)
    assert again.info == m.info
    (tmp_path / "bad.onnx").write_bytes(b"not a model")
    with pytest.raises(InputError, match="not an ONNX detector model"):
        load_model(tmp_path / "bad.onnx")


def test_train_detector_refuses_a_cnn_without_an_onnx_name(tmp_path):
    from lasersteer.cli import main

    (tmp_path / "img").mkdir()
    (tmp_path / "ann").mkdir()
    assert main(["train-detector", "--images", str(tmp_path / "img"), "--masks", str(tmp_path / "ann"),
                 "--architecture", "cnn", "--out", str(tmp_path / "m.npz")]) == 2


# Views where the pixel model alone keeps a false region (2026-12-18: the second stage with
# bounded features rejects the held-out view 6320's by itself, so two views with instruments).
@pytest.mark.parametrize("seed,tools", [(7128, True), (7343, True)])
def test_the_unets_second_opinion_drops_a_false_region_the_pixel_model_keeps(seed, tools):
    import dataclasses

    from lasersteer.sim.randomize import HELD_OUT_RANGES, TRAIN_RANGES, random_view
    from lasersteer.vision.residues import detect

    ranges = dataclasses.replace(TRAIN_RANGES, tools=(2, 2), tube=1.0) if tools else HELD_OUT_RANGES
    v = random_view(seed, ranges)

    def false_regions(d):
        return match_regions(regions_to_labels(d.regions, v.labels.shape), v.labels).false_positives

    alone = detect(v.image, DetectorConfig(cnn_veto=0.0))
    both = detect(v.image)
    assert false_regions(alone) >= 1 and false_regions(both) == 0
    assert any("convolutional model disagrees" in c.reason for c in both.candidates)


def test_the_bench_scenes_first_frames_show_every_residue_to_the_detector():
    """The closed-loop bench's ten scenes (`lasersteer bench`, seeds 100-109) and the fault
    matrix's three (`benchmarks/bench_faults.py`, seeds 1-3), their first frames as the simulation
    renders them: the default detector finds every residue. A second stage refitted on softened
    views (2026-12-18, withdrawn) scored seed 109's textured residue 0.43 and cost the bench 4
    points of cover; a glint streak across fault-matrix seed 2's residue made its texture read
    three times a residue's (score 0.30, a quarter of the residue untreated in every scenario)."""
    from lasersteer.cli import _sim_config
    from lasersteer.sim.endoscope import make_scene
    from lasersteer.sim.loop import SimConfig, make_drive

    configs = [_sim_config(seed, 3 + (seed - 100) % 3, "follow", "model", "detection") for seed in range(100, 110)]
    configs += [SimConfig(seed=seed) for seed in (1, 2, 3)]
    missed = []
    for cfg in configs:
        pc = cfg.plant
        drive = make_drive(cfg.drive, pc, pc.size_wh, arm_weight=cfg.arm_weight, arm_hold_gain=cfg.arm_hold_gain)
        # As sim.loop builds the scene and its first frame.
        scene = make_scene(cfg.seed, n_regions=cfg.n_regions, size_wh=pc.size_wh, radius_px=cfg.region_radius_px,
                           spot_diameter_px=cfg.spot_diameter_px, noise_sigma=pc.noise_sigma,
                           keep_clear_xy=drive.spot_px(), keep_clear_px=40.0)
        first = scene.render(drive.spot_px().copy(), laser="aim", rng=np.random.default_rng(cfg.seed + 7919))
        m = match_regions(regions_to_labels(detect_regions(first.image, cfg.detector), scene.labels.shape),
                          scene.labels)
        if len(m.ious) < m.n_true:
            missed.append(cfg.seed)
    assert missed == []


def test_the_tissue_shift_of_a_still_weakly_textured_view_does_not_flicker():
    # Family member 5024's scene: measured at a quarter of 768 px, the still tissue's shift
    # changed by up to 0.66 px over four frames (the monitor's tissue-motion limit is 0.8 px).
    scene = make_scene(5024, n_regions=5, noise_sigma=2.7, keep_clear_xy=(384.0, 288.0), keep_clear_px=40.0)
    rng = np.random.default_rng(1)
    tracker = Tracker(scene.render((384.0, 288.0), rng=rng).image, regions=[], shift_every=1)
    shifts = []
    for i in range(100):  # the spot moving, the surgical beam on every other frame
        frame = scene.render((384.0 + 0.5 * i, 288.0), laser="surgical" if i % 2 else "aim", rng=rng).image
        shifts.append(tracker.update(frame).shift_px)
    shifts = np.array(shifts)
    assert np.hypot(*(shifts[4:] - shifts[:-4]).T).max() < 0.3
    assert np.abs(shifts).max() < 0.3


def test_a_lost_region_is_found_again_with_the_aiming_spot_parked_on_it():
    # While the steering waits for a lost region (blood over it, say) the aiming beam stays parked on
    # the residue, and every re-detection sees it there: a green spot inside the residue took the
    # candidate's score from 0.99 to 0.49, the region was never found again, and the procedure
    # skipped it (the safety matrix's tracker-loss scene). The spot is filled in before detecting.
    scene = make_scene(3, n_regions=1, radius_px=(12.0, 14.0), keep_clear_xy=(384, 288), keep_clear_px=40)
    centre = np.argwhere(scene.labels > 0).mean(axis=0)[::-1]
    rng = np.random.default_rng(0)
    tracker = Tracker(scene.render((384.0, 288.0), laser="aim", rng=rng).image, redetect_every=2)
    (rid,) = [r.id for r in tracker.update(scene.render((384.0, 288.0), laser="aim", rng=rng).image).regions]
    parked = centre + np.array([-2.0, 1.0])
    plain = detect_regions(scene.render(parked, laser="aim", rng=rng).image)
    assert not plain  # the case: the spot on the residue hides it from a whole-frame detection
    tracker.mark_lost(rid)
    for _ in range(6):
        state = tracker.update(scene.render(parked, laser="aim", rng=rng).image)
    assert np.hypot(*(np.asarray(state.spot) - parked)) < 0.5
    assert not [r for r in state.regions if r.lost], "the region was not found again"


def _look_frame(seed: int, look: str, spot=None, laser: str = "aim"):
    """A frame of the closed loop's scene ``seed`` through the camera of ``look``."""
    from lasersteer.sim.family import make_drive
    from lasersteer.sim.loop import SimConfig, sim_scene

    cfg = SimConfig(seed=seed, n_regions=3 + seed % 3, look=look)
    scene, camera = sim_scene(cfg, make_drive(None, cfg.plant, cfg.plant.size_wh))
    frame = scene.render(spot, laser=laser if spot is not None else "off", rng=np.random.default_rng(seed))
    return scene, camera(frame.image, frame.fov)


def test_white_tissue_under_a_tinted_light_is_not_a_spot():
    # The held-out light is bluish: a glint or a white residue on red mucosa then rises more in
    # blue than in red or green, and the whole-frame search took it for a blue aiming beam in
    # 12 of 40 spotless frames (these four among them; RESULTS.md, vision, 2026-12-24). A beam
    # adds its own colour; white adds all three.
    for seed in (2, 5, 11, 17):
        _, image = _look_frame(seed, "held-out-raw")
        assert find_spot(image) is None, seed


def test_a_faint_spot_in_the_beams_known_colour_is_found_by_its_contrast_to_the_frames_noise():
    # A softer camera (a blur after the sensor clipped) leaves the aiming spot at a third of the
    # absolute score a spot needed: 9 of 40 found before, whole frame. Its contrast to the frame's
    # own noise is what tells it; a faint blob counts only in the beam's known colour.
    green = DetectorConfig(spot_colour="green")
    errors, found_auto = [], 0
    for seed in (0, 1, 2, 4, 6, 7):
        scene, _ = _look_frame(seed, "soft-raw")
        xy = (300.0 + 7 * seed, 260.0 + 5 * seed)
        _, image = _look_frame(seed, "soft-raw", xy)
        m = find_spot(image, config=green)
        assert m is not None, seed
        errors.append(np.hypot(m.xy[0] - xy[0], m.xy[1] - xy[1]))
        assert find_spot(image, near=(xy[0] + 6, xy[1] - 4), config=green) is not None
        _, spotless = _look_frame(seed, "soft-raw")
        assert find_spot(spotless, config=green) is None
    assert max(errors) < 0.6


def _spot_on_mucosa(gain: float, noise: float, amp: float, seed: int = 0, xy=(80.3, 60.6)) -> np.ndarray:
    """A 160x120 frame of textured pink mucosa (BGR) with a green Gaussian spot of ``amp`` at
    ``xy``, under an exposure ``gain`` and sensor noise of ``noise`` (0-1 units), as uint8."""
    rng = np.random.default_rng(seed)
    h, w = 120, 160
    base = np.empty((h, w, 3))
    base[:] = (0.45, 0.35, 0.75)
    base += (cv2.GaussianBlur(rng.normal(0, 1, (h, w)), (0, 0), 3) * 0.03)[..., None]
    yy, xx = np.mgrid[:h, :w]
    base[..., 1] += amp * np.exp(-((xx - xy[0]) ** 2 + (yy - xy[1]) ** 2) / (2 * 1.6 ** 2))
    return np.clip((gain * base + rng.normal(0, noise, base.shape)) * 255, 0, 255).astype(np.uint8)


def test_how_clearly_a_spot_stands_out_is_measured_against_its_own_frames_noise():
    from lasersteer.control.gate import GateConfig

    green = DetectorConfig(spot_colour="green")
    min_z = GateConfig().min_spot_z
    bright = find_spot(_spot_on_mucosa(1.0, 0.004, 0.3), config=green)
    # The same view at 0.4 of the exposure: the score (a contrast) falls with it, under the 0.08
    # the gate once asked of every spot; how far the spot stands above the frame's noise does not.
    dark = find_spot(_spot_on_mucosa(0.4, 0.0016, 0.3), config=green)
    assert dark.score < 0.08 <= bright.score and dark.score == pytest.approx(0.4 * bright.score, rel=0.1)
    assert dark.z == pytest.approx(bright.z, rel=0.25) and dark.z > 5 * min_z
    assert find_spot(_spot_on_mucosa(0.4, 0.0016, 0.3), near=(83.0, 58.0), config=green).z > 5 * min_z
    # A noisy sensor: as bright a spot by its score, and hardly above the noise.
    for seed in range(3):
        noisy = find_spot(_spot_on_mucosa(1.0, 0.1, 0.5, seed), config=green)
        assert noisy.score > 0.2 and noisy.z < min_z, (seed, noisy)


def test_a_faint_blob_far_from_where_the_commands_put_the_spot_is_no_spot():
    # The `train` look's seed 2029: a residue hid the aiming spot, and JPEG noise at its edge 21 px
    # away, fainter than the gate trusts, was taken for it: a knock each time (13 actuation faults
    # in a fault-free run). Far from where the spot should be, a faint blob is no spot; a strong
    # one still is (a knock must show), and so is a faint one where the spot should be.
    from lasersteer.control.gate import GateConfig
    from lasersteer.vision.track import SpotTracker

    green = DetectorConfig(spot_colour="green")
    min_z = GateConfig().min_spot_z
    there = (80.3, 60.6)
    for seed in range(3):
        faint = _spot_on_mucosa(1.0, 0.1, 0.5, seed, xy=(110.3, 60.6))
        assert find_spot(faint, config=green).z < min_z  # (the case: a faint blob)
        expect = (np.array(there), 6.0, min_z)
        t = SpotTracker(5.0, green, remember_tissue=False)
        assert t.update(faint) is not None  # told nothing, it is taken
        t = SpotTracker(5.0, green, remember_tissue=False)
        assert t.update(faint, expect) is None and t.rejected_faint == 1
        assert t.update(faint, (np.array((108.0, 62.0)), 6.0, min_z)) is not None  # where it should be
        strong = _spot_on_mucosa(1.0, 0.004, 0.3, seed, xy=(110.3, 60.6))
        assert SpotTracker(5.0, green, remember_tissue=False).update(strong, expect) is not None


def test_another_look_changes_the_frames_and_no_look_changes_nothing():
    from lasersteer.errors import InputError
    from lasersteer.sim.loop import SimConfig

    scene, plain = _look_frame(3, None, (384.0, 288.0))
    _, looked = _look_frame(3, "train", (384.0, 288.0))
    _, again = _look_frame(3, "train", (384.0, 288.0))
    assert np.array_equal(plain, scene.render((384.0, 288.0), laser="aim", rng=np.random.default_rng(3)).image)
    assert np.array_equal(looked, again)  # seeded
    assert np.abs(looked.astype(int) - plain.astype(int)).mean() > 5
    with pytest.raises(InputError, match="unknown look"):
        SimConfig(look="sepia")


def test_a_surgical_spot_on_a_white_residue_in_strong_light_is_still_tracked():
    # Where the loop lases, a surgical spot on a white residue clips nearly whole. Judging its
    # colour from the few unclipped pixels near the last spot lost 26 of 60 such spots under this
    # look (the loop then lost the spot 30 times in one procedure): the search near the last spot
    # does not judge colour, and the whole-frame one only where enough pixels are unclipped.
    scene, _ = _look_frame(1000, "train-raw")
    ys, xs = np.nonzero((scene.labels > 0) & ~scene.glints)
    rng = np.random.default_rng(0)
    found = 0
    for _ in range(16):
        j = rng.integers(len(xs))
        xy = np.array([xs[j], ys[j]], float) + rng.uniform(-0.5, 0.5, 2)
        _, image = _look_frame(1000, "train-raw", xy, laser="surgical")
        m = find_spot(image, near=xy + rng.uniform(-3, 3, 2))
        found += m is not None and np.hypot(*(np.asarray(m.xy) - xy)) <= 1.5
    assert found >= 15


def _followed(seed: int, look: str, tracker) -> tuple[list, list]:
    """The spot as ``tracker`` follows it under ``look``: the aiming beam crosses from tissue to a
    residue, the surgical beam scans on there for 12 frames, then the laser is off for 4.
    (errors of the surgical frames, px, None where no spot; spots claimed in the frames without)."""
    from lasersteer.sim.family import make_drive
    from lasersteer.sim.loop import SimConfig, sim_scene

    cfg = SimConfig(seed=seed, n_regions=3 + seed % 3, look=look)
    scene, camera = sim_scene(cfg, make_drive(None, cfg.plant, cfg.plant.size_wh))
    rng = np.random.default_rng(seed)
    ys, xs = np.nonzero(scene.fov & ~scene.glints & (scene.labels > 0))
    j = rng.integers(len(xs))
    goal = np.array([xs[j], ys[j]], float)
    tissue = np.argwhere(scene.fov & (scene.labels == 0) & ~scene.glints)[:, ::-1]
    start = tissue[np.argmin(np.abs(np.hypot(*(tissue - goal).T) - 30.0))].astype(float)
    path = [(start + (goal - start) * k / 8, "aim") for k in range(9)]
    path += [(goal + (k + 1) * np.array([0.8, 0.5]), "surgical") for k in range(12)] + [(None, "off")] * 4
    errors, claims = [], []
    for xy, laser in path:
        frame = scene.render(xy, laser=laser, rng=rng)
        m = tracker.update(camera(frame.image, frame.fov))
        if laser == "surgical":
            errors.append(None if m is None else float(np.hypot(*(np.asarray(m.xy) - xy))))
        elif laser == "off" and m is not None:
            claims.append(m)
    return errors, claims


def test_a_surgical_spot_whose_colour_does_not_show_is_tracked_by_the_light_it_adds():
    # Under this look the surgical beam clips a white residue and the camera's white balance
    # tints what clipped: the beam's colour hardly shows, and the colour search alone lost 8 and
    # 12 of these 12 frames (RESULTS.md, vision, 2026-12-24 evening). The tracker's memory of the
    # tissue without the spot finds it by the light it adds.
    from lasersteer.vision import SpotTracker

    for seed in (3, 11):
        errors, _ = _followed(seed, "train-raw", SpotTracker(5.0))
        assert all(e is not None and e <= 1.0 for e in errors), (seed, errors)
        blind, _ = _followed(seed, "train-raw", SpotTracker(5.0, remember_tissue=False))
        assert sum(e is None or e > 1.5 for e in blind) >= 6, seed  # what the colour alone makes of it


def test_an_aiming_spot_scanned_under_a_jpeg_camera_keeps_the_tissue_it_is_judged_by(monkeypatch):
    # The `train` look of closed-loop seed 2017 (JPEG): the aiming spot comes in at a transit's
    # speed and scans a residue's rim at 0.9 px a frame. JPEG codes colour over 16 px blocks, so
    # the spot's own colour changed the ring round the tracker's memory as it moved; judged in
    # colour, the ring read as blood flooding in, the memory under the spot was marked not known
    # and the spot lost with it (21 scan frames of 80 here; 93 of 299 frames in the closed loop).
    # Judged in luminance (coded over 8 px blocks, within the keep-out) it keeps the spot.
    from lasersteer.sim.family import make_drive
    from lasersteer.sim.loop import SimConfig, sim_scene
    from lasersteer.vision import SpotTracker, track
    from lasersteer.vision.detect import channel_max

    cfg = SimConfig(seed=2017, look="train")
    scene, camera = sim_scene(cfg, make_drive(None, cfg.plant, cfg.plant.size_wh))
    rng = np.random.default_rng(0)
    a, b = np.array([371.8, 276.2]), np.array([440.0, 170.0])
    path = [a] * 10 + [a + (b - a) * k / 25 for k in range(1, 26)] + [b + k * np.array([-0.9, 0.3]) for k in range(1, 81)]
    frames = [camera(scene.render(p, laser="aim", rng=rng).image, scene.fov) for p in path]

    def missed(tracker):
        bad = []
        for i, (f, p) in enumerate(zip(frames, path)):
            m = tracker.update(f)
            if i >= 35 and (m is None or np.hypot(*(np.asarray(m.xy) - p)) > 1.5):
                bad.append(i)
        return bad

    assert len(missed(SpotTracker(5.0))) <= 2
    monkeypatch.setattr(track, "_change", lambda x, y: channel_max(np.abs(x.astype(np.int16) - y)).astype(np.float32))
    assert len(missed(SpotTracker(5.0))) >= 12


def test_a_lost_spot_is_not_claimed_where_nothing_adds_light():
    # The laser off (the spot hidden), the whole-frame search took white tissue under a tinted
    # light for the beam in each of these frames; the tissue remembered without the spot shows
    # that nothing there adds light.
    from lasersteer.vision import SpotTracker

    for seed in (0, 2, 3):
        errors, claims = _followed(seed, "train-raw", SpotTracker(5.0))
        assert not claims, (seed, claims)
        assert sum(e is not None and e <= 1.5 for e in errors) >= 11, errors
        if seed != 0:
            _, blind = _followed(seed, "train-raw", SpotTracker(5.0, remember_tissue=False))
            assert len(blind) >= 3, seed  # what the colour alone makes of it


def test_a_clipped_white_blob_is_not_the_beam_to_a_search_without_a_memory():
    # Over the whole frame, with no memory of the tissue to judge the light it adds by, a blob
    # that clips every channel but the beam's own cannot show the beam's colour: a glint or a
    # residue the camera clips. In seed 0 the colour alone took one for the spot in all 4 frames
    # the laser was off; under `bright-raw` (the mucosa's red clipped everywhere, so that no pixel
    # told a colour when every channel was asked to be below clipping) a glint 160 px off was taken
    # for a green beam hidden on a clipped residue, and the procedure stopped as a stall (closed
    # loop seed 2012). The beam itself is still found where it clips its own channel only.
    from lasersteer.sim.family import make_drive
    from lasersteer.sim.loop import SimConfig, sim_scene
    from lasersteer.vision import SpotTracker

    _, blind = _followed(0, "train-raw", SpotTracker(5.0, remember_tissue=False))
    assert not blind, blind
    cfg = SimConfig(seed=2012, look="bright-raw")
    scene, camera = sim_scene(cfg, make_drive(None, cfg.plant, cfg.plant.size_wh))
    rng = np.random.default_rng(0)
    glints = np.argwhere(scene.glints & scene.fov)
    assert len(glints), "the view needs a glint for this test"

    def shot(xy, laser):
        frame = scene.render(xy, laser=laser, rng=rng)
        return camera(frame.image, frame.fov)

    assert find_spot(shot(None, "off"), None, 5.0, DetectorConfig(spot_colour="green")) is None
    tissue = np.argwhere(scene.fov & (scene.labels == 0) & ~cv2.dilate(scene.glints.astype(np.uint8),
                                                                        np.ones((15, 15), np.uint8)).astype(bool))
    found = 0
    for j in rng.choice(len(tissue), 6, replace=False):
        xy = tissue[j][::-1].astype(float)
        m = find_spot(shot(xy, "aim"), None, 5.0, DetectorConfig(spot_colour="green"))
        found += m is not None and np.hypot(*(np.asarray(m.xy) - xy)) <= 1.5
    assert found >= 5, found


def test_a_colour_peak_beside_the_light_the_spot_adds_is_not_taken_for_the_spot():
    # Under this look a residue clips white, and its rim against pink tissue scores as the beam's
    # colour in the centre-surround. With the aiming spot on a residue's outer pass, the colour's
    # peak sat on that rim 2-3 px from the spot, passed the added-light test (the spot's light is
    # within its radius), and the closed loop burned outside the allowed area in 33 frames
    # (seed 2001, RESULTS.md, vision, 2026-12-24 late). The light added, where it disagrees, is
    # the spot; the check against the colour's centre is what this test fails without.
    import cv2

    from lasersteer.sim.family import make_drive
    from lasersteer.sim.loop import SimConfig, sim_scene

    cfg = SimConfig(seed=2001, look="train-raw")
    scene, camera = sim_scene(cfg, make_drive(None, cfg.plant, cfg.plant.size_wh))
    rng = np.random.default_rng(0)
    depth = cv2.distanceTransform((scene.labels > 0).astype(np.uint8), cv2.DIST_L2, 5)
    far_from_glints = cv2.dilate(scene.glints.astype(np.uint8), np.ones((9, 9), np.uint8)) == 0
    ys, xs = np.nonzero((depth > 2.0) & (depth < 2.6) & scene.fov & far_from_glints)  # the outer pass
    first = scene.render(None, laser="off", rng=rng)
    memory = camera(first.image, first.fov)
    errors, unflagged = [], []
    for laser in ("aim", "surgical"):
        for _ in range(12):
            j = rng.integers(len(xs))
            xy = np.array([xs[j], ys[j]], float) + rng.uniform(-0.5, 0.5, 2)
            frame = scene.render(xy, laser=laser, rng=rng)
            m = find_spot(camera(frame.image, frame.fov), near=xy + rng.uniform(-2, 2, 2), tissue=memory)
            assert m is not None, (laser, xy)
            errors.append(round(float(np.hypot(*(np.asarray(m.xy) - xy))), 2))
            unflagged.append(errors[-1] if not m.partial else 0.0)
    # A surgical spot nearly all behind the residue's clipped white has only its halo on the
    # tissue side to be seen by, and a centre off towards that side: flagged ``partial``.
    assert max(unflagged) <= 1.5 and sum(e <= 1.5 for e in errors) >= 22, str(errors)


def test_a_spot_centred_on_the_light_it_adds_is_as_close_and_the_setting_is_checked():
    from lasersteer.errors import InputError
    from lasersteer.vision import SpotTracker

    errors, claims = _followed(3, "train-raw", SpotTracker(5.0, DetectorConfig(spot_centre="added light")))
    assert all(e is not None and e <= 1.0 for e in errors) and not claims, errors
    with pytest.raises(InputError):
        DetectorConfig(spot_centre="centroid")


def test_the_spot_search_s_fast_statistics_are_numpy_s_bit_for_bit():
    # The per-frame spot search replaced NumPy's slow paths by cheaper ones that must give the
    # same values exactly: a different last bit moves a closed loop's whole trajectory.
    from lasersteer.vision.detect import channel_max, channel_min, median_1d, percentile_1d

    rng = np.random.default_rng(7)
    for t in range(400):
        n = int(rng.integers(1, 300))
        dtype = (np.float32, np.float64, np.int16)[t % 3]
        x = rng.normal(0.0, rng.uniform(0.01, 50.0), n)
        x = (np.round(x) if dtype is np.int16 else np.round(x, 1) if t % 5 == 0 else x).astype(dtype)
        assert median_1d(x) == float(np.median(x))
        if dtype is not np.int16:
            q = float(rng.choice([20.0, 50.0, 97.0, rng.uniform(0, 100)]))
            assert percentile_1d(x.astype(np.float64), q) == float(np.percentile(x.astype(np.float64), q))
    assert np.isnan(median_1d(np.zeros(0, np.float32)))
    im = rng.uniform(0, 1, (17, 23, 3)).astype(np.float32)
    assert np.array_equal(channel_max(im), im.max(axis=2)) and np.array_equal(channel_min(im), im.min(axis=2))
    d = rng.integers(-255, 256, (9, 11, 3)).astype(np.int16)
    assert np.array_equal(channel_max(d), d.max(axis=2))


def test_the_round_spot_fit_refuses_a_singular_system():
    # LAPACK's gesv is called directly (np.linalg.solve's wrapper cost most of the fit): a flat
    # score (a singular system) must end the fit with None, as before, and a round spot still fits.
    from lasersteer.vision.detect import _fit_round_spot

    flat = np.zeros((30, 30))
    assert _fit_round_spot(flat, np.ones((30, 30), bool), 15.0, 15.0, 5.0) is None
    yy, xx = np.mgrid[0:30, 0:30]
    spot = np.exp(-((xx - 14.3) ** 2 + (yy - 15.6) ** 2) / (2 * 1.7 ** 2))
    fit = _fit_round_spot(spot, np.ones((30, 30), bool), 15.0, 15.0, 5.0)
    assert fit is not None and abs(fit[0] - 14.3) < 1e-3 and abs(fit[1] - 15.6) < 1e-3 and abs(fit[2] - 1.7) < 1e-3


def _moved_frames(seed: int, look: str | None, rng: np.random.Generator):
    """The spot on tissue, then moved 8 px, then back where it was, under ``look``: (frames,
    where it was, the motion, a point on tissue for a decoy)."""
    from lasersteer.sim.family import make_drive
    from lasersteer.sim.loop import SimConfig, sim_scene

    cfg = SimConfig(seed=seed, n_regions=3 + seed % 3, look=look)
    scene, camera = sim_scene(cfg, make_drive(None, cfg.plant, cfg.plant.size_wh))
    ys, xs = np.nonzero(scene.fov & ~scene.glints & (scene.labels == 0))
    j, k = rng.integers(len(xs), size=2)
    p = np.array([xs[j], ys[j]], float)
    a = rng.uniform(0, 2 * np.pi)
    mv = 8.0 * np.array([np.cos(a), np.sin(a)])
    frames = []
    for xy in (p, p + mv, p):
        f = scene.render(xy, laser="aim", rng=rng)
        frames.append(camera(f.image, f.fov))
    return frames, p, mv, (float(xs[k]), float(ys[k]))


def test_the_spot_is_found_by_the_motion_the_drive_gave_it_and_a_still_view_gives_none():
    # A steering whose measured spot stands still while the drive is told to move it (a glint
    # taken for a faint beam: the bright-raw closed loop, seed 2001) asks where the light that
    # moved is. Under the looks' report seeds the spot moved 8 px is found within a pixel; two
    # frames with the spot still never give one, JPEG looks included, whose blocks change by
    # 10-20 grey levels where they flip (the pair of a light gone and come, its share of what
    # stands out there, and the spot search's own word are what hold them off).
    from lasersteer.vision import SpotTracker

    rng = np.random.default_rng(7)
    found, claimed = [], []
    for look in ("train-raw", "held-out-raw", "bright-raw", None):
        for seed in (1000, 1001, 1002):
            (f0, f1, f2), p, mv, decoy = _moved_frames(seed, look, rng)
            m = SpotTracker(5.0).relocate(f0, f1, mv, decoy)
            found.append(None if m is None else round(float(np.hypot(*(np.asarray(m.xy) - p - mv))), 2))
            claimed.append(SpotTracker(5.0).relocate(f0, f2, mv, decoy))
    for look in ("train", "held-out", "bright"):
        for seed in (1000, 1001, 1002, 1003):
            (f0, _, f2), p, mv, decoy = _moved_frames(seed, look, rng)
            claimed.append(SpotTracker(5.0).relocate(f0, f2, mv, decoy))
    assert sum(e is not None and e <= 1.0 for e in found) >= 11, found
    assert not any(claimed), [c for c in claimed if c is not None]


def test_a_relocated_tracker_follows_the_moved_spot_and_never_takes_the_decoy_again():
    from lasersteer.vision import SpotTracker
    from lasersteer.vision.detect import find_moved_spot

    rng = np.random.default_rng(3)
    (f0, f1, _), p, mv, _ = _moved_frames(1001, "train-raw", rng)
    # A decoy the whole-frame search prefers: a brighter green blob, the same in every frame.
    decoy = (float(p[0]) + 60.0, float(p[1]))
    if not (0 < decoy[0] < f0.shape[1] - 10):
        decoy = (float(p[0]) - 60.0, float(p[1]))
    frames = []
    for f in (f0, f1):
        g = f.copy()
        cv2.circle(g, (int(decoy[0]), int(decoy[1])), 3, (40, 255, 40), -1)
        frames.append(g)
    t = SpotTracker(5.0)
    first = t.update(frames[0])
    assert first is not None and np.hypot(first.xy[0] - decoy[0], first.xy[1] - decoy[1]) < 2.0  # taken
    m = t.relocate(frames[0], frames[1], mv, first.xy)
    assert m is not None and np.hypot(*(np.asarray(m.xy) - p - mv)) <= 1.0
    assert t.decoys and np.hypot(t.decoys[0][0] - decoy[0], t.decoys[0][1] - decoy[1]) < 2.0
    lost = SpotTracker(5.0)
    lost.decoys = list(t.decoys)
    again = lost.update(frames[1])  # a whole-frame search with the decoy known
    assert again is None or np.hypot(*(np.asarray(again.xy) - p - mv)) <= 1.5
    assert find_moved_spot(frames[0], frames[0], 5.0, mv) is None
    with pytest.raises(ImageError):
        find_moved_spot(frames[0], frames[1][:10], 5.0, mv)


def test_a_glint_brighter_than_a_faint_spot_beside_it_is_passed_over_for_the_spot():
    # Under the bright-raw look a glint 45 px from the faint aiming spot scores higher in the
    # beam's colour. Where the tissue memory round the spot is not known yet (a spot just taken
    # up), the near search took the glint's peak, found it adds no light, and gave up: the spot
    # stayed lost for seconds (closed loop, seed 2001). The next strongest peak is the spot.
    import cv2

    from lasersteer.sim.family import make_drive
    from lasersteer.sim.loop import SimConfig, sim_scene
    import importlib

    det = importlib.import_module("lasersteer.vision.detect")  # the module, not vision's detect()
    cfg = SimConfig(seed=2001, look="bright-raw")
    scene, camera = sim_scene(cfg, make_drive(None, cfg.plant, cfg.plant.size_wh))
    rng = np.random.default_rng(0)
    p = np.array([372.0, 295.0])
    first = scene.render(None, laser="off", rng=rng)
    memory = camera(first.image, first.fov)
    known = np.ones(memory.shape[:2], bool)
    cv2.circle(known.view(np.uint8), (372, 295), 12, 0, -1)
    frame = scene.render(p, laser="aim", rng=rng)
    image = camera(frame.image, frame.fov)
    green = DetectorConfig(spot_colour="green")
    assert np.hypot(*(np.asarray(find_spot(image, p + 2, config=green).xy) - p)) > 30  # the glint, without memory
    m = find_spot(image, p + 2, config=green, tissue=memory, tissue_known=known)
    assert m is not None and np.hypot(*(np.asarray(m.xy) - p)) <= 1.0, m
    old = det._SKIPPED_PEAKS
    try:
        det._SKIPPED_PEAKS = 0
        assert find_spot(image, p + 2, config=green, tissue=memory, tissue_known=known) is None
    finally:
        det._SKIPPED_PEAKS = old


def test_beam_blind_is_where_the_beams_channel_is_clipped():
    from lasersteer import LaserSteerError
    from lasersteer.vision import beam_blind

    im = np.full((4, 5, 3), 120, np.uint8)
    im[0, 0] = 255  # clipped white: blind to every beam
    im[1, 1, 1] = 255  # green clipped only
    im[2, 2, 2] = 255  # red clipped only
    assert beam_blind(im).sum() == 1 and beam_blind(im)[0, 0]
    assert beam_blind(im, "green").sum() == 2 and beam_blind(im, "green")[1, 1]
    assert beam_blind(im, "red").sum() == 2 and beam_blind(im, "red")[2, 2]
    assert beam_blind(im.astype(np.float32) / 255.0, "blue").sum() == 1
    with pytest.raises(LaserSteerError, match="beam colour"):
        beam_blind(im, "violet")
    im[3, 3, 1] = 246  # 9 grey levels below clipping: blind to a beam that needs 4 % of the scale
    assert not beam_blind(im, "green")[3, 3] and beam_blind(im, "green", headroom=0.04)[3, 3]
    assert beam_blind(im, "green", headroom=0.04).sum() == 3
    with pytest.raises(LaserSteerError, match="headroom"):
        beam_blind(im, "green", headroom=1.5)


def test_the_light_added_is_judged_against_the_noise_of_the_tissue_the_memory_kept(monkeypatch):
    # A camera whose frames repeat their noise (a temporal noise filter; the renderer draws each
    # frame's noise from four): the memory equals the frame exactly except in the disc it kept
    # from before the spot came, so the difference's noise over the window is zero and the kept
    # disc's own noise (here with the tissue 5 grey levels darker then) stood as a spot 17 000
    # robust sigmas clear (family member 5359, an actuation fault). Judged against the noise of
    # the kept disc's rim too, it is no spot; a real one there still is.
    from lasersteer.vision import track
    from lasersteer.vision.detect import _added_light, _as_float_bgr

    scene = make_scene(3)
    green = DetectorConfig(spot_colour="green")
    P = np.array([300.0, 250.0])
    frame = scene.render(None, "off", rng=np.random.default_rng(1)).image
    h, w = frame.shape[:2]
    disc = np.zeros((h, w), np.uint8)
    cv2.circle(disc, (300, 250), 12, 1, -1)
    disc = disc.astype(bool)
    for seed in range(3):
        old = np.random.default_rng(seed).normal(0, 2.8, frame.shape) - 5.0
        tissue = frame.copy()
        tissue[disc] = np.clip(frame.astype(float) + old, 0, 255).astype(np.uint8)[disc]
        assert find_spot(frame, near=P, config=green, tissue=tissue, tissue_kept=disc) is None
        # What the test catches: judged by the window's noise alone, the kept disc is a spot.
        broken = find_spot(frame, near=P, config=green, tissue=tissue)
        assert broken is not None and broken.method == "added light" and broken.z > 1000, broken
        spot = scene.render(P + 1.0, "aim", rng=np.random.default_rng(1)).image
        m = find_spot(spot, near=P, config=green, tissue=tissue, tissue_kept=disc)
        assert m is not None and np.hypot(*(np.asarray(m.xy) - (P + 1.0))) < 0.3 and m.z > 20, m
        # With fresh noise in the frame (a real camera's), the window measures the noise and the
        # kept part is not asked: a blurred surgical spot's own tail reaches it, and a floor from
        # it lost such spots on clipped residues (`train-raw`). Here the kept disc's rim is far
        # noisier than the rest, and the light added is judged exactly as without it.
        noisy = np.clip(spot + np.random.default_rng(10 + seed).normal(0, 1.5, frame.shape), 0, 255).astype(np.uint8)
        yy, xx = np.mgrid[:h, :w]
        rim = ((xx - 300) ** 2 + (yy - 250) ** 2 > 100) & disc
        dirty = frame.copy()
        dirty[rim] = np.clip(frame + np.random.default_rng(seed).normal(0, 20, frame.shape), 0, 255).astype(np.uint8)[rim]
        win = np.s_[230:271, 280:321]
        im = _as_float_bgr(noisy[win])
        judged = _added_light(im, dirty[win], None, 5.0, disc[win])[4]
        alone = _added_light(im, dirty[win], None, 5.0)[4]
        assert judged(0.05) == alone(0.05) > 10, (judged(0.05), alone(0.05))
    # The tracker tells the search which disc its memory kept.
    seen = []

    def spy(*a, **k):
        seen.append(k.get("tissue_kept"))
        return real(*a, **k)

    real = track.find_spot
    monkeypatch.setattr(track, "find_spot", spy)
    tracker = track.SpotTracker(5.0, green)
    for k in range(3):
        tracker.update(scene.render(P, "aim", rng=np.random.default_rng(k)).image)
    kept = seen[-1]
    # (the disc it kept round the last spot)
    assert kept is not None and kept[250, 311] and kept[250, 300] and not kept[250, 330] and kept.sum() > 400



def test_a_round_fit_with_nothing_of_the_spot_to_fit_is_no_fit():
    # Pixels clipped round the spot's centre (a residue clipping one channel) leave the fit only
    # pixels that hold nothing of the spot: its steps were ~0 or wild, and the start came back as
    # the fit, a whole pixel, or one 1.9 px off (`train` 2027: the spot measured 2-3 px to and fro
    # while it stood, and the gate's jump test held the scan for 30 s at 24 % treated). The
    # centre's standard error says so; a clipped core with the spot's flanks left still fits.
    from lasersteer.vision.detect import _fit_round_spot

    yy, xx = np.mgrid[:41, :41]
    truth = np.array([20.4, 19.7])
    for amplitude in (0.1, 0.03):
        score = amplitude * np.exp(-((xx - truth[0]) ** 2 + (yy - truth[1]) ** 2) / (2 * 1.9 ** 2))
        score = score + np.random.default_rng(0).normal(0, 0.004, xx.shape)
        r2 = (xx - 20) ** 2 + (yy - 20) ** 2
        for core, expect in ((0, True), (3, True), (8, False)):
            fit = _fit_round_spot(score, r2 > core * core, 20.0, 20.0, 5.0)
            assert (fit is not None) == expect, (amplitude, core, fit)
            if fit is not None:
                assert np.hypot(*(np.array(fit[:2]) - truth)) < 0.5, (amplitude, core, fit)
