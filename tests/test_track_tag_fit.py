"""The corner fit (tag_fit.py): a tag's corners fitted to its printed pattern, motion blur
included, against tags drawn here with a known homography and blur."""

import cv2
import numpy as np
import pytest

from fvla.calibrate.tags import tag_cells
from fvla.tracking.apriltag import TagDetector
from fvla.tracking.config import DetectConfig
from fvla.tracking.tag_fit import fit_tag

FAMILY = "tag36h11"
SIZE = 96


def drawn_tag(tag_id: int, corners: np.ndarray, blur: np.ndarray, rng: np.random.Generator,
              occluder: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """A grey image of the tag whose black square's corners (pupil's order) are ``corners`` at
    mid-exposure, moving by ``blur`` over the exposure: the printed cells warped at 4x, averaged
    over 16 instants, area-reduced, blurred by the optics (sigma 0.8 px), on a grey background,
    with sensor noise; ``occluder`` (x0, y0, x1, y1) is painted dark over it first."""
    up, texel = 4, 32
    cells = tag_cells(FAMILY, tag_id).astype(np.float32)
    n = cells.shape[0]
    texture = np.pad(np.kron(cells, np.ones((texel, texel), np.float32)), 2 * texel, constant_values=0.45)
    square = np.array([[1, n - 1], [n - 1, n - 1], [n - 1, 1], [1, 1]], np.float32) * texel + 2 * texel - 0.5
    acc = np.zeros((SIZE * up, SIZE * up), np.float32)
    for s in (np.arange(16) + 0.5) / 16 - 0.5:
        c = ((corners + s * blur + 0.5) * up - 0.5).astype(np.float32)
        acc += cv2.warpPerspective(texture, cv2.getPerspectiveTransform(square, c), acc.shape[::-1],
                                   flags=cv2.INTER_LINEAR, borderValue=0.45)
    image = cv2.resize(acc / 16, (SIZE, SIZE), interpolation=cv2.INTER_AREA)
    if occluder is not None:
        x0, y0, x1, y1 = occluder
        image[y0:y1, x0:x1] = 0.1
    image = cv2.GaussianBlur(image, (0, 0), 0.8)
    return np.clip(25 + 190 * image + rng.normal(0, 2.0, image.shape), 0, 255).astype(np.uint8)


def random_tag(rng: np.random.Generator, blur_px: float):
    half = rng.uniform(12, 17)
    a = rng.uniform(0, 2 * np.pi)
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    corners = np.array([[-1, 1], [1, 1], [1, -1], [-1, -1]]) * half @ R.T + SIZE / 2 + rng.normal(0, 1.2, (4, 2))
    d = rng.uniform(0, 2 * np.pi)
    return int(rng.integers(0, 50)), corners, blur_px * np.array([np.cos(d), np.sin(d)])


def side(corners: np.ndarray) -> float:
    return float(np.mean(np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1)))


@pytest.fixture(scope="module")
def detector():
    return TagDetector(FAMILY, min_white_black_diff=15)


def detected(detector, image, tag_id):
    found = [d for d in detector.detect(image) if d.tag_id == tag_id]
    return found[0] if found else None


def test_blurred_tags_come_out_their_true_size_where_pupils_quads_shrink(detector):
    rng = np.random.default_rng(3)
    pupil_scale, fit_scale, fit_err, pupil_err, blur_err = [], [], [], [], []
    while len(fit_scale) < 10:
        tag_id, corners, blur = random_tag(rng, rng.uniform(3.0, 6.0))
        image = drawn_tag(tag_id, corners, blur, rng)
        d = detected(detector, image, tag_id)
        if d is None:
            continue
        # the guess: 40% short, as a share of the predicted motion learned from earlier tags may be
        fit = fit_tag(image, d.corners_px, FAMILY, tag_id, blur_px=blur * 0.6)
        assert fit is not None
        pupil_scale.append(side(d.corners_px) / side(corners) - 1)
        fit_scale.append(side(fit.corners_px) / side(corners) - 1)
        pupil_err.append(np.abs(d.corners_px - corners).max())
        fit_err.append(np.abs(fit.corners_px - corners).max())
        blur_err.append(min(np.linalg.norm(fit.blur_px - blur), np.linalg.norm(fit.blur_px + blur)))
        assert fit.rms < fit.rms_before
    assert np.mean(pupil_scale) < -0.002  # pupil's quads shrink: a pose from them lies too far
    assert abs(np.mean(fit_scale)) < abs(np.mean(pupil_scale)) / 3
    assert np.median(fit_err) < 0.5 * np.median(pupil_err)
    assert max(fit_err) < 0.25
    assert np.median(blur_err) < 0.6  # and the exposure's motion is found from a guess 40% short


def test_a_foreshortened_tag_is_blurred_as_the_image_is(detector):
    # Seen at about 63°, a tag's modules are half as wide one way: the image's own blur,
    # isotropic in the image, spans twice as many modules across them, and a template blurred
    # isotropically on the tag would make it too small.
    rng = np.random.default_rng(8)
    fit_scale, pupil_scale = [], []
    while len(fit_scale) < 8:
        tag_id, corners, _ = random_tag(rng, 0.0)
        a = rng.uniform(0, np.pi)
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        squash = R @ np.diag([1.0, 0.45]) @ R.T
        corners = (corners - SIZE / 2) @ squash.T * 1.3 + SIZE / 2
        image = drawn_tag(tag_id, corners, np.zeros(2), rng)
        d = detected(detector, image, tag_id)
        if d is None:
            continue
        fit = fit_tag(image, d.corners_px, FAMILY, tag_id)
        assert fit is not None
        fit_scale.append(side(fit.corners_px) / side(corners) - 1)
        pupil_scale.append(side(d.corners_px) / side(corners) - 1)
    assert abs(np.mean(fit_scale)) < 0.0012 and np.std(fit_scale) < 0.002
    assert abs(np.mean(fit_scale)) < abs(np.mean(pupil_scale))


def test_a_still_tag_keeps_its_corners_or_gets_better_ones(detector):
    rng = np.random.default_rng(4)
    for _ in range(6):
        tag_id, corners, _ = random_tag(rng, 0.0)
        image = drawn_tag(tag_id, corners, np.zeros(2), rng)
        d = detected(detector, image, tag_id)
        fit = fit_tag(image, d.corners_px, FAMILY, tag_id)
        if fit is not None:
            assert np.abs(fit.corners_px - corners).max() < np.abs(d.corners_px - corners).max() + 0.03
            assert np.linalg.norm(fit.blur_px) < 1.0


def test_a_finger_over_part_of_the_tag_does_not_pull_its_corners(detector):
    rng = np.random.default_rng(5)
    corners, blur = np.array([[30.0, 66.0], [66.0, 66.0], [66.0, 30.0], [30.0, 30.0]]), np.array([4.0, 1.0])
    for occluder in ((36, 36, 46, 46), (28, 28, 40, 36)):  # over the bits; over the top-left corner
        image = drawn_tag(7, corners, blur, rng, occluder=occluder)
        d = detected(detector, image, 7)
        fit = fit_tag(image, d.corners_px, FAMILY, 7, blur_px=blur * 0.6)
        assert np.abs(fit.corners_px - corners).max() < min(0.3, np.abs(d.corners_px - corners).max())


def test_fits_that_go_wrong_are_refused():
    rng = np.random.default_rng(6)
    corners = np.array([[30.0, 66.0], [66.0, 66.0], [66.0, 30.0], [30.0, 30.0]])
    image = drawn_tag(3, corners, np.zeros(2), rng)
    far_off = corners + [[0, 0], [0, 0], [0, 0], [4.0, 4.0]]  # a corner 4 px off: a shift past fit_max_shift
    fit = fit_tag(image, far_off, FAMILY, 3, config=DetectConfig(fit_max_shift=0.02))
    assert fit is None
    assert fit_tag(np.full((SIZE, SIZE), 128, np.uint8), corners, FAMILY, 3) is None  # no tag there: no gain
    assert fit_tag(image, corners * 0.1, FAMILY, 3) is None  # too small to fit
    assert fit_tag(image, np.repeat(corners[:1], 4, axis=0) + [[0, 0], [40, 0], [80, 0], [120, 0]],
                   FAMILY, 3) is None  # a degenerate quad (its corners on one line)
