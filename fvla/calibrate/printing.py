"""Printables at exact physical scale (reportlab): the calibration target of a ``target.json`` and
the tags of a ``gripper.json``, each page carrying what is needed to check the print.

Sizes are what the software assumes: an AprilTag's size is the edge of its black square (its
modules are that over 8 for tag36h11's 6x6 data plus border, over 7 for tag25h9, over 6 for
tag16h5), a checkerboard's square its edge.
Every page has a 100 mm scale bar to measure with a ruler, and the parameters printed in its
margin; print at "actual size" (no fit-to-page). Tags are drawn from the AprilTag family's own
codes in the AprilTag project's orientation (:mod:`fvla.calibrate.tags`). The PDFs are
byte-identical for the same inputs (reportlab's invariant mode).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fvla.calibrate.gripper import Gripper
from fvla.calibrate.tags import black_square_modules, tag_cells
from fvla.calibrate.target import AprilGrid, Checkerboard, Target
from fvla.errors import FvlaError
from fvla.files import write_bytes_atomic

PAPERS_MM = {"a4": (210.0, 297.0), "letter": (215.9, 279.4), "a3": (297.0, 420.0), "a2": (420.0, 594.0),
             "a1": (594.0, 841.0), "tabloid": (279.4, 431.8)}
PT_PER_MM = 72.0 / 25.4
SCALE_BAR_MM = 100.0
TEXT_MM = 22.0  # the margin band at the bottom: parameters and the scale bar


@dataclass(frozen=True)
class Printed:
    path: Path
    page_mm: tuple[float, float]
    warnings: tuple[str, ...]
    placed_mm: dict  # what was drawn where: {"origin": (x, y) of the target frame's origin from the page's top-left}


def paper_size(name: str, landscape: bool = False) -> tuple[float, float]:
    try:
        w, h = PAPERS_MM[name.lower()]
    except KeyError:
        raise FvlaError(f"unknown paper {name!r}; use one of {', '.join(PAPERS_MM)}") from None
    return (h, w) if landscape else (w, h)


class _Page:
    """A reportlab canvas in millimetres from the page's top-left, y down (as the target frame)."""

    def __init__(self, size_mm: tuple[float, float], title: str) -> None:
        from reportlab.pdfgen import canvas

        self.w, self.h = size_mm
        self.buffer = io.BytesIO()
        self.c = canvas.Canvas(self.buffer, pagesize=(self.w * PT_PER_MM, self.h * PT_PER_MM), invariant=1)
        self.c.setTitle(title)
        self.c.setAuthor("fisheye-vla")

    def box(self, x: float, y: float, w: float, h: float, grey: float = 0.0) -> None:
        self.c.setFillGray(grey)
        self.c.rect(x * PT_PER_MM, (self.h - y - h) * PT_PER_MM, w * PT_PER_MM, h * PT_PER_MM, stroke=0, fill=1)

    def line(self, x0: float, y0: float, x1: float, y1: float, width_mm: float = 0.2, grey: float = 0.0) -> None:
        self.c.setStrokeGray(grey)
        self.c.setLineWidth(width_mm * PT_PER_MM)
        self.c.line(x0 * PT_PER_MM, (self.h - y0) * PT_PER_MM, x1 * PT_PER_MM, (self.h - y1) * PT_PER_MM)

    def text(self, x: float, y: float, s: str, size_pt: float = 8.0, centre: bool = False) -> None:
        self.c.setFillGray(0.0)
        self.c.setFont("Helvetica", size_pt)
        draw = self.c.drawCentredString if centre else self.c.drawString
        draw(x * PT_PER_MM, (self.h - y) * PT_PER_MM, s)

    def cells(self, cells: np.ndarray, x: float, y: float, module_mm: float) -> None:
        """Black modules (0) of a binary grid, top-left at (x, y); runs merged per row so that
        abutting modules leave no hairline seams."""
        for r, row in enumerate(cells):
            c = 0
            while c < len(row):
                if row[c]:
                    c += 1
                    continue
                start = c
                while c < len(row) and not row[c]:
                    c += 1
                self.box(x + start * module_mm, y + r * module_mm, (c - start) * module_mm, module_mm)

    def scale_bar(self, x: float, y: float) -> None:
        """A 100 mm bar, ticks every 10 mm: measure it to check the print's scale."""
        self.box(x, y, SCALE_BAR_MM, 1.0)
        for k in range(11):
            self.line(x + 10 * k, y, x + 10 * k, y - (3.0 if k % 5 == 0 else 1.5), 0.25)
        self.text(x + SCALE_BAR_MM + 3, y + 1.0, "100 mm: measure it; print at actual size, no fit-to-page", 7)

    def finish(self) -> bytes:
        self.c.showPage()
        self.c.save()
        return self.buffer.getvalue()


def target_pdf(target: Target, out: str | Path, paper: str = "a4", landscape: bool = False,
               margin_mm: float = 10.0) -> Printed:
    """The target at exact scale, centred above the margin band; a target larger than the paper
    is put on a page just big enough, with a warning that names a paper that fits."""
    out = Path(out)
    if isinstance(target, AprilGrid):
        module = target.tag_size_m * 1000 / black_square_modules(target.tag_family)
        quiet = max(target.tag_spacing * target.tag_size_m * 1000, module)  # white around the grid, as a tag needs
        w_mm, h_mm = (v * 1000 for v in target.size_m())
        params = (f"AprilGrid {target.tag_family}: {target.rows} x {target.cols} tags, ids {target.first_id}.."
                  f"{target.first_id + target.rows * target.cols - 1}, tag size {target.tag_size_m * 1000:.2f} mm "
                  f"(black square), spacing {target.tag_spacing:g} x tag size")
    elif isinstance(target, Checkerboard):
        quiet = target.square_m * 1000
        w_mm, h_mm = (v * 1000 for v in target.size_m())
        params = (f"Checkerboard: {target.rows} x {target.cols} inner corners, squares {target.square_m * 1000:.2f} mm, "
                  "top-left square black")
    else:
        raise FvlaError(f"cannot print a {type(target).__name__}")
    need = (w_mm + 2 * quiet + 2 * margin_mm, h_mm + 2 * quiet + 2 * margin_mm + TEXT_MM)
    page = paper_size(paper, landscape)
    warnings = []
    fits = lambda size: need[0] <= size[0] + 1e-9 and need[1] <= size[1] + 1e-9  # noqa: E731
    if not fits(page) and fits(page[::-1]):
        page = page[::-1]  # the other orientation of the same paper
    if not fits(page):
        larger = [n for n, size in PAPERS_MM.items() if fits(size) or fits(size[::-1])]
        warnings.append(f"the target needs {need[0]:.0f} x {need[1]:.0f} mm with its margins and does not fit "
                        f"{paper}{' landscape' if landscape else ''} ({page[0]:.0f} x {page[1]:.0f} mm): written on a "
                        f"{need[0]:.0f} x {need[1]:.0f} mm page; print it on {larger[0] if larger else 'a plotter'} "
                        "or make the target smaller")
        page = need
    pdf = _Page(page, out.stem)
    x0 = (page[0] - w_mm) / 2
    y0 = (page[1] - TEXT_MM - h_mm) / 2
    if isinstance(target, AprilGrid):
        pitch = target.pitch_m * 1000
        for r in range(target.rows):
            for c in range(target.cols):
                cells = tag_cells(target.tag_family, target.tag_id(r, c))[1:-1, 1:-1]  # the black square
                pdf.cells(cells, x0 + c * pitch, y0 + r * pitch, module)
    else:
        cells = (np.indices((target.rows + 1, target.cols + 1)).sum(axis=0) % 2).astype(np.uint8)
        pdf.cells(cells, x0, y0, target.square_m * 1000)
    band = page[1] - TEXT_MM + 6
    pdf.text(margin_mm, band, params, 8)
    pdf.text(margin_mm, band + 4.5, "The target frame's origin is the top-left corner of the top-left "
             f"{'tag' if isinstance(target, AprilGrid) else 'square'}; x right, y down.", 7)
    pdf.scale_bar(margin_mm, band + 11)
    write_bytes_atomic(out, pdf.finish())
    return Printed(out, page, tuple(warnings), {"origin": (x0, y0)})


def _face(T_gripper_tag: np.ndarray) -> str:
    """The gripper face a tag sits on: its outward normal (the tag frame's -z) as ±x/±y/±z."""
    n = -T_gripper_tag[:3, 2]
    k = int(np.argmax(np.abs(n)))
    return f"{'+' if n[k] > 0 else '-'}{'xyz'[k]}"


def tags_pdf(gripper: Gripper, out: str | Path, paper: str = "a4", margin_mm: float = 10.0) -> Printed:
    """The gripper's tags at their true size (its finger tags at theirs), each in a white quiet
    zone of two modules with cut marks at its corners, its id and face (or finger), and an arrow
    to the tag frame's up (-y): glue it so."""
    out = Path(out)
    modules = black_square_modules(gripper.tag_family)  # also: a family this project cannot draw is an error
    items = [(tag_id, gripper.tag_size_m * 1000, f"face {_face(T)}") for tag_id, T in zip(gripper.tag_ids, gripper.T_gripper_tag)]
    items += [(f.tag_id, f.size_m * 1000, f"finger, {_face(f.T_gripper_tag_shut)} side") for f in gripper.finger_tags]
    largest = max(size for _, size, _ in items)
    cell_w = largest * 1.5 + 8.0  # the tag in its two-module quiet zone, and room for the marks between neighbours
    cell_h = largest * 1.5 + 16.0  # and for the arrow above and the label below
    page = paper_size(paper)
    cols = max(1, int((page[0] - 2 * margin_mm) // cell_w))
    rows_fit = int((page[1] - 2 * margin_mm - TEXT_MM) // cell_h)
    warnings = []
    if rows_fit * cols < len(items):
        raise FvlaError(f"{len(items)} tags of up to {largest:.1f} mm do not fit one {paper} page; use a larger paper")
    pdf = _Page(page, out.stem)
    placed = {}
    for k, (tag_id, size, where) in enumerate(items):
        module = size / modules
        quiet = 2 * module
        r, c = divmod(k, cols)
        qx = margin_mm + c * cell_w + 4.0
        qy = margin_mm + r * cell_h + 8.0
        x, y = qx + quiet, qy + quiet
        pdf.cells(tag_cells(gripper.tag_family, int(tag_id))[1:-1, 1:-1], x, y, module)
        placed[int(tag_id)] = (x, y)
        side = size + 2 * quiet
        for cx, cy, dx, dy in ((qx, qy, -1, -1), (qx + side, qy, 1, -1), (qx, qy + side, -1, 1), (qx + side, qy + side, 1, 1)):
            pdf.line(cx + dx * 0.8, cy, cx + dx * 3.5, cy, 0.15, 0.3)  # cut marks just outside the quiet zone
            pdf.line(cx, cy + dy * 0.8, cx, cy + dy * 3.5, 0.15, 0.3)
        mid = qx + side / 2
        pdf.line(mid, qy - 1.5, mid, qy - 6.5, 0.3)  # the arrow: the tag frame's -y, "up" in the tag image
        pdf.line(mid, qy - 6.5, mid - 1.5, qy - 4.8, 0.3)
        pdf.line(mid, qy - 6.5, mid + 1.5, qy - 4.8, 0.3)
        pdf.text(mid + 2.5, qy - 4.0, "up", 6)
        pdf.text(mid, qy + side + 4.5, f"{gripper.tag_family} id {tag_id}, {where}", 7, centre=True)
    band = page[1] - TEXT_MM + 6
    sizes = f"{gripper.tag_size_m * 1000:.2f} mm black square" + (
        f"; {len(gripper.finger_tags)} finger tags of {', '.join(f'{f.size_m * 1000:.2f}' for f in gripper.finger_tags)} mm"
        if gripper.finger_tags else "")
    pdf.text(margin_mm, band, f"gripper {gripper.name}: {len(gripper.tag_ids)} tags, {sizes}; "
             "cut on the marks, keep the white border, glue with the arrow as the gripper.json places it", 7.5)
    pdf.scale_bar(margin_mm, band + 11)
    write_bytes_atomic(out, pdf.finish())
    return Printed(out, page, tuple(warnings), placed)
