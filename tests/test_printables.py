"""Printables: the PDFs rasterised (pypdfium2) at a known resolution, the tags or the
checkerboard found again in the raster, and ids, layout, orientation and physical size checked
(within 0.2 % of nominal); the nominal layout command and its errors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from fvla.calibrate.cli import main
from fvla.calibrate.gripper import BoxBody, box_tag_layout, load_gripper
from fvla.calibrate.printing import PAPERS_MM, tags_pdf, target_pdf
from fvla.calibrate.target import AprilGrid, Checkerboard, tag_corners_tag
from fvla.errors import FvlaError
from fvla.tracking.apriltag import TagDetector

DPI = 300.0
PX_PER_MM = DPI / 25.4


def raster(path, dpi: float = DPI) -> np.ndarray:
    import pypdfium2

    page = pypdfium2.PdfDocument(str(path))[0]
    return cv2.cvtColor(page.render(scale=dpi / 72.0).to_numpy(), cv2.COLOR_BGR2GRAY)


def page_mm(grey: np.ndarray) -> tuple[float, float]:
    return grey.shape[1] / PX_PER_MM, grey.shape[0] / PX_PER_MM


def fit_similarity(model_mm: np.ndarray, image_px: np.ndarray) -> tuple[float, float, np.ndarray]:
    """Scale, rotation (deg) and residuals (px) of image = s R model + t (Umeyama)."""
    mu_m, mu_i = model_mm.mean(0), image_px.mean(0)
    a, b = model_mm - mu_m, image_px - mu_i
    U, S, Vt = np.linalg.svd(b.T @ a)
    R = U @ Vt
    scale = S.sum() / (a**2).sum()
    residual = image_px - (scale * a @ R.T + mu_i)
    return scale, float(np.degrees(np.arctan2(R[1, 0], R[0, 0]))), np.linalg.norm(residual, axis=1)


def scale_bar_mm(grey: np.ndarray) -> float:
    """The 100 mm bar: the longest run of dark pixels along a row of the page's lower band."""
    band = grey[int(grey.shape[0] * 0.8):] < 128
    best = 0
    for row in band:
        edges = np.flatnonzero(np.diff(np.concatenate(([0], row.astype(np.int8), [0]))))
        if len(edges):
            best = max(best, int((edges[1::2] - edges[::2]).max()))
    return best / PX_PER_MM


def test_an_aprilgrid_prints_at_exact_scale_with_its_ids_upright_in_its_layout(tmp_path):
    grid = AprilGrid(rows=4, cols=5, tag_size_m=0.03, tag_spacing=0.3, first_id=7)
    printed = target_pdf(grid, tmp_path / "target.pdf", "a4")
    assert printed.warnings == () and printed.page_mm == PAPERS_MM["a4"][::-1]  # turned to landscape to fit
    grey = raster(printed.path)
    np.testing.assert_allclose(page_mm(grey), printed.page_mm, atol=0.2)
    found = {d.tag_id: d.corners_px for d in TagDetector().detect(grey)}
    corners = grid.tag_corners_target()
    assert set(found) == set(corners)
    model = np.concatenate([corners[i][:, :2] * 1000 for i in sorted(found)])
    image = np.concatenate([found[i] for i in sorted(found)])
    scale, rotation, residual = fit_similarity(model, image)
    assert abs(scale / PX_PER_MM - 1) < 0.002  # the printed size: within 0.2 % of nominal
    assert abs(rotation) < 0.05 and residual.max() < 1.5  # upright (pupil's corner order), in the layout to 0.13 mm
    origin = image.mean(0) - scale * model.mean(0)  # where the target frame's origin landed
    np.testing.assert_allclose(origin / PX_PER_MM, printed.placed_mm["origin"], atol=0.1)
    assert abs(scale_bar_mm(grey) - 100.0) < 0.2
    (tmp_path / "again").mkdir()
    assert target_pdf(grid, tmp_path / "again" / "target.pdf").path.read_bytes() == printed.path.read_bytes()


def test_a_checkerboard_prints_at_exact_scale(tmp_path):
    board = Checkerboard(rows=6, cols=8, square_m=0.025)
    grey = raster(target_pdf(board, tmp_path / "board.pdf", "a4").path)
    ok, found = cv2.findChessboardCornersSB(grey, (board.cols, board.rows), flags=cv2.CALIB_CB_ACCURACY)
    assert ok
    model = board.corners_target()[:, :2] * 1000
    image = found.reshape(-1, 2)
    # OpenCV may list the corners from either end; try both orders
    fits = [fit_similarity(model, im) for im in (image, image[::-1])]
    scale, _, residual = min(fits, key=lambda f: f[2].max())
    assert abs(scale / PX_PER_MM - 1) < 0.002 and residual.max() < 1.0


def test_a_target_too_big_for_the_paper_is_warned_about_and_not_cut(tmp_path):
    printed = target_pdf(AprilGrid(rows=8, cols=8, tag_size_m=0.04), tmp_path / "big.pdf", "a4")
    assert len(printed.warnings) == 1 and "does not fit a4" in printed.warnings[0] and "a1" in printed.warnings[0]
    grey = raster(printed.path)
    assert len(TagDetector().detect(grey)) == 64  # every tag on the (larger) page


@pytest.mark.parametrize("family, modules", [("tag36h11", 8), ("tag25h9", 7)])
def test_a_grippers_tags_print_at_true_size_with_their_ids_upright(tmp_path, family, modules):
    gripper = box_tag_layout("left", 12, 0.025, family=family)
    printed = tags_pdf(gripper, tmp_path / "tags.pdf", "a4")
    # 600 dpi: the rasteriser fattens every fill by about a third of a pixel per edge, 0.1 % of a
    # 25 mm tag here (a ruler on paper sees the ink, not this)
    grey = raster(printed.path, 2 * DPI)
    px_per_mm = 2 * DPI / 25.4
    found = {d.tag_id: d.corners_px for d in TagDetector(family).detect(grey)}
    assert set(found) == set(gripper.tag_ids)
    model = tag_corners_tag(gripper.tag_size_m)[:, :2] * 1000
    module_px = 25 / modules * px_per_mm
    for tag_id, image in found.items():
        _, rotation, residual = fit_similarity(model, image)
        assert abs(rotation) < 0.1 and residual.max() < 1.0  # upright: the tag frame's -y is the page's up
        # The size from the ink itself: the black border's top row and left column, their length
        # as the summed darkness across them (the rasteriser's anti-aliasing is area coverage).
        (x0, y0), (x1, y1) = image.min(axis=0), image.max(axis=0)
        row = grey[int(y0 + module_px / 2), int(x0 - module_px):int(x1 + module_px)]
        column = grey[int(y0 - module_px):int(y1 + module_px), int(x0 + module_px / 2)]
        for profile in (row, column):
            length_mm = float((255.0 - profile).sum() / 255.0) / px_per_mm
            # 25 mm within 0.3 %: 0.1 % of ink spread and one raster pixel (0.042 mm)
            assert abs(length_mm / 25.0 - 1) < 0.003, (tag_id, length_mm)
        np.testing.assert_allclose(image.min(axis=0) / px_per_mm, printed.placed_mm[tag_id], atol=0.15)
        # the quiet zone: two modules of white around the black square
        x0, y0 = (image.min(axis=0) - 2 * module_px * 0.9).astype(int)
        x1, y1 = (image.max(axis=0) + 2 * module_px * 0.9).astype(int)
        ring = grey[y0:y1, x0:x1].copy()
        inner = (image.min(axis=0) - [x0, y0] - 2).astype(int), (image.max(axis=0) - [x0, y0] + 2).astype(int)
        ring[inner[0][1]:inner[1][1], inner[0][0]:inner[1][0]] = 255
        assert ring.min() > 200, tag_id


def test_the_layout_command_writes_a_nominal_gripper_and_refuses_what_does_not_fit(tmp_path, capsys):
    out = tmp_path / "g.json"
    assert main(["layout", "--body", "0.10,0.06,0.07", "--tag-size", "0.03", "--name", "left", "--out", str(out)]) == 0
    made = load_gripper(out)
    default = box_tag_layout("left", 0, 0.03)
    assert made.tag_ids == default.tag_ids
    for a, b in zip(made.T_gripper_tag, default.T_gripper_tag):
        np.testing.assert_allclose(a, b, atol=1e-9)
    three = box_tag_layout("r", 0, 0.02, BoxBody(0.12, 0.05, 0.06), faces="-z:3,+y:1")
    xs = sorted(T[0, 3] for T in three.T_gripper_tag[:3])
    np.testing.assert_allclose(xs, [-0.04, 0.0, 0.04], atol=1e-9)  # three shares of the 12 cm back
    assert main(["layout", "--body", "0.05,0.03,0.03", "--tag-size", "0.03", "--name", "x", "--out", str(out)]) == 2
    assert "do not fit" in capsys.readouterr().err
    with pytest.raises(FvlaError, match="FACE:COUNT"):
        box_tag_layout("x", 0, 0.02, faces="back:2")
    assert main(["print", "tags", str(out), "--out", str(tmp_path / "t.pdf"), "--paper", "b5"]) == 2
    assert "unknown paper" in capsys.readouterr().err


def test_the_layout_command_declares_occluders_and_refuses_a_bad_box(tmp_path, capsys):
    out = tmp_path / "g.json"
    base = ["layout", "--body", "0.10,0.06,0.07", "--tag-size", "0.03", "--name", "left", "--out", str(out)]
    assert main([*base, "--occluder=-0.014,-0.12,-0.14,0.014,-0.03,-0.1", "--occluder=-0.03,-0.11,-0.15,0.03,-0.04,-0.09"]) == 0
    made = load_gripper(out)
    assert len(made.occluders) == 2
    np.testing.assert_allclose(made.occluders[0].lo_gripper, [-0.014, -0.12, -0.14])
    np.testing.assert_allclose(made.occluders[1].hi_gripper, [0.03, -0.04, -0.09])
    capsys.readouterr()
    assert main([*base, "--occluder=0,0,0,0.1,0.1"]) == 2
    assert "give six numbers" in capsys.readouterr().err
    assert main([*base, "--occluder=0,0,0,0.1,-0.1,0.1"]) == 2
    assert "every max above its min" in capsys.readouterr().err


def test_finger_tags_are_laid_out_and_printed_at_their_own_size(tmp_path, capsys):
    out = tmp_path / "g.json"
    assert main(["layout", "--body", "0.10,0.06,0.07", "--tag-size", "0.03", "--name", "left", "--out", str(out),
                 "--finger-tags", "0.02"]) == 0
    assert "8 tags (2 on the fingers), ids 0..7" in capsys.readouterr().out
    made = load_gripper(out)
    assert [f.tag_id for f in made.finger_tags] == [6, 7] and all(f.size_m == 0.02 for f in made.finger_tags)
    printed = tags_pdf(made, tmp_path / "tags.pdf", "a4")
    grey = raster(printed.path, DPI)
    px_per_mm = DPI / 25.4
    found = {d.tag_id: d.corners_px for d in TagDetector().detect(grey)}
    assert set(found) == set(made.all_tag_ids())
    for tag_id, corners in found.items():
        edge_mm = float(np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1).mean()) / px_per_mm
        assert abs(edge_mm - (20.0 if tag_id >= 6 else 30.0)) < 0.3, (tag_id, edge_mm)
    assert main(["layout", "--body", "0.10,0.06,0.07", "--tag-size", "0.03", "--name", "left", "--out", str(out),
                 "--finger-tags", "0.02:+x"]) == 2
    assert "not '+x'" in capsys.readouterr().err
