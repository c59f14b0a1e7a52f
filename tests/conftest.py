import cv2
import numpy as np
import pytest
from hypothesis import settings

# The same examples on every run: CI must not fail on an example a previous run never tried.
# (Explore with more examples locally: pytest --hypothesis-seed=N, or raise max_examples.)
settings.register_profile("lasersteer", derandomize=True, print_blob=True)
settings.load_profile("lasersteer")


def ellipse_labels(shape_hw, specs):
    """Label image with one filled ellipse per (cx, cy, length, width, angle_deg) spec, labelled 1..n."""
    labels = np.zeros(shape_hw, np.uint8)
    for i, (cx, cy, length, width, ang) in enumerate(specs, start=1):
        cv2.ellipse(labels, (int(round(cx)), int(round(cy))), (int(length / 2), int(width / 2)), ang, 0, 360, i, -1)
    return labels


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture
def files(tmp_path):
    """An example frame and its label mask written as PNGs: (folder, image path, labels path, start xy)."""
    from lasersteer.sim.scene import example_scene

    image, labels, start = example_scene(seed=1, n_regions=3)
    img_p, lab_p = tmp_path / "frame.png", tmp_path / "labels.png"
    cv2.imwrite(str(img_p), image)
    cv2.imwrite(str(lab_p), labels)
    return tmp_path, img_p, lab_p, start
