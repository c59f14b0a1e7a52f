import numpy as np
import pytest

from lasersteer import ImageError, Tracker, detect_regions, detect_spot
from lasersteer.sim.endoscope import make_scene
from lasersteer.vision.detect import DetectorConfig, region_mask
from lasersteer.vision.evaluate import match_regions, regions_to_labels


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_regions_are_found_with_good_iou_and_no_false_region(seed):
    scene = make_scene(seed, n_regions=5)
    frame = scene.render(None, laser="off")
    found = detect_regions(frame.image)
    m = match_regions(regions_to_labels(found, frame.labels.shape), frame.labels)
    assert m.recall >= 0.8
    assert m.false_positives == 0
    assert np.mean(m.ious) >= 0.85


def test_pale_pink_residues_are_found():
    # Seed 107's residues 1 and 3 are only ~0.105 whiter than the mucosa; a 0.12 seed margin
    # missed both (recall 0.5).
    scene = make_scene(107, n_regions=4, radius_px=(10.0, 24.0))
    frame = scene.render((384, 288), laser="aim")
    m = match_regions(regions_to_labels(detect_regions(frame.image), frame.labels.shape), frame.labels)
    assert m.recall == 1.0 and m.false_positives == 0


def test_detected_outlines_do_not_overshoot_the_residues():
    # The laser trusts the outline: it must not reach out over healthy tissue. (Before the
    # outline refinement worked, ~7 % of detected pixels lay outside the residues.)
    import cv2

    outside = inside = 0
    for seed in (3000, 3001, 3002):
        scene = make_scene(seed, n_regions=4, radius_px=(10.0, 24.0))
        mask = region_mask(scene.render((384, 288), laser="aim").image)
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
        assert not region_mask(frame.image).any()


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 6])
def test_cords_and_lit_rims_are_not_residues(seed):
    # Whitish cords (a nerve, a ridge) and the lit rim of a dark recess pass the colour cues;
    # only their shape (long and narrow) tells them from residues. Seeds 4 and 6: a rim that
    # only the refined outline shows as one (the shape checks run after the refinement too).
    scene = make_scene(seed, n_regions=2, n_confusers=5)
    frame = scene.render(None, laser="off")
    assert scene.confusers.sum() > 1000
    found = detect_regions(frame.image)
    m = match_regions(regions_to_labels(found, frame.labels.shape), frame.labels)
    assert m.recall == 1.0 and m.false_positives == 0
    unfiltered = detect_regions(frame.image, DetectorConfig(max_elongation=float("inf")))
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


def test_tracking_keeps_ids_and_follows_motion():
    scene = make_scene(2, n_regions=5)
    first = scene.render((300.0, 300.0))
    tracker = Tracker(first.image)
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


def test_tracker_recovers_a_lost_region_by_redetection():
    scene = make_scene(4, n_regions=3)
    frame = scene.render(None)
    tracker = Tracker(frame.image, redetect_every=1)
    tracker._tracks[0].lost = True  # as if CSRT had reported failure
    state = tracker.update(frame.image)
    assert not any(r.lost for r in state.regions)
    assert [r.id for r in state.regions] == [1, 2, 3]


@pytest.mark.parametrize("bad, match", [
    (np.zeros((40, 40), np.uint8), "grey"),
    (np.zeros((40, 40, 3), np.int32), "dtype"),
    (np.zeros((0, 0, 3), np.uint8), "empty"),
    (np.full((8, 8, 3), np.nan, np.float32), "NaN"),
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
