"""The study's outputs: ``placement.md`` and ``placement.csv`` (the paper's Table "Offline
placement" layout, with the retention and the oracle's rates), ``placement.png`` (the gains over
the global-only input with their intervals, the paper's Fig. 3b) and ``placement.json``."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import cv2
import numpy as np

from fvla.files import write_bytes_atomic, write_text_atomic

ROWS = (
    ("ee_vs_random_one", "EE − random, one each"),
    ("two_ee_vs_one_ee", "Two EE − one EE"),
    ("all_vs_one_ee", "All candidates − one EE"),
    ("object_vs_random_one", "Object − random, one"),
    ("object_vs_random_three", "Object − random, three"),
    ("exact_vs_snapped_0_30", "Exact ray − anchor-snapped, EE 0-30° off-axis"),
    ("ee_vs_random_one_still", "EE − random, one each, both hands still"),
)
GAIN_LABELS = {"random1": "random", "ee1": "one EE", "ee2": "two EE", "all": "all", "object1": "object",
               "random3": "3 random", "object3": "3 object"}


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}"


def markdown(result: dict) -> str:
    lines = [f"Offline placement: paired gains with 95% episode-clustered intervals "
             f"({result['windows']} windows, {result['episodes']} episodes).", "",
             "| Contrast | Δ (mm) | 95% CI | windows |", "|---|---:|---|---:|"]
    for key, label in ROWS:
        c = result["contrasts"][key]
        lines.append(f"| {label} | {_fmt(c['estimate'])} | [{_fmt(c['ci95'][0])}, {_fmt(c['ci95'][1])}] | {c['windows']} |")
    r = result["retention_two_ee"]
    lines += ["", f"Retention (two EE gain / all-candidate gain): {_fmt(r['estimate'])} "
              f"[{_fmt(r['ci95'][0])}, {_fmt(r['ci95'][1])}] over {r['windows']} two-handed windows.", "",
              "| Oracle's best direction within | of an EE | chance | difference, 95% CI | windows with a candidate that near |",
              "|---|---:|---:|---|---:|"]
    for t, o in result["oracle"].items():
        d = o["hit_minus_chance"]
        reachable = o.get("reachable_rate", {}).get("estimate")
        lines.append(f"| {t}° | {_pct(o['hit_rate']['estimate'])}% | {_pct(o['chance_rate']['estimate'])}% | "
                     f"{_pct(d['estimate'])} [{_pct(d['ci95'][0])}, {_pct(d['ci95'][1])}] points | {_pct(reachable)}% |")
    lines += ["", f"Windows with both hands still: {result['still_windows']}."]
    return "\n".join(lines) + "\n"


def table_csv(result: dict) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["contrast", "delta_mm", "ci_low_mm", "ci_high_mm", "windows", "episodes"])
    for key, _ in ROWS:
        c = result["contrasts"][key]
        writer.writerow([key, c["estimate"], *c["ci95"], c["windows"], c["episodes"]])
    for key, c in result["gains"].items():
        writer.writerow([f"gain_{key}", c["estimate"], *c["ci95"], c["windows"], c["episodes"]])
    return buf.getvalue()


def gains_plot(result: dict) -> np.ndarray:
    """Horizontal bars: g(S) per condition with its interval (black whiskers)."""
    gains = [(GAIN_LABELS[k], v) for k, v in result["gains"].items() if v["estimate"] is not None]
    width, row, left, margin = 760, 34, 120, 40
    height = 2 * margin + row * len(gains)
    image = np.full((height, width, 3), 255, np.uint8)
    values = [x for _, g in gains for x in (g["estimate"], *g["ci95"]) if x is not None] + [0.0]
    lo, hi = min(values), max(values)
    span = (hi - lo) or 1.0
    x = lambda v: int(left + (width - left - margin) * (v - lo) / span)  # noqa: E731
    cv2.line(image, (x(0.0), margin - 10), (x(0.0), height - margin + 10), (120, 120, 120), 1)
    for k, (label, g) in enumerate(gains):
        y = margin + k * row + row // 2
        cv2.putText(image, label, (8, y + 5), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        colour = (60, 60, 230) if "EE" in label else (150, 150, 150)
        cv2.rectangle(image, (min(x(0.0), x(g["estimate"])), y - 9), (max(x(0.0), x(g["estimate"])), y + 9), colour, -1)
        if None not in g["ci95"]:
            cv2.line(image, (x(g["ci95"][0]), y), (x(g["ci95"][1]), y), (0, 0, 0), 2)
        cv2.putText(image, f"{g['estimate']:.2f}", (x(hi) - 50 if x(g["estimate"]) > width - 90 else x(g["estimate"]) + 6, y - 11),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(image, "endpoint-error reduction vs global only (mm), 95% episode-clustered CI", (8, 20),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return image


def write_report(result: dict, out: Path) -> dict[str, Path]:
    paths = {"json": out / "placement.json", "md": out / "placement.md", "csv": out / "placement.csv",
             "png": out / "placement.png"}
    write_text_atomic(paths["json"], json.dumps(result, indent=1) + "\n")
    write_text_atomic(paths["md"], markdown(result))
    write_text_atomic(paths["csv"], table_csv(result))
    write_bytes_atomic(paths["png"], cv2.imencode(".png", gains_plot(result))[1].tobytes())
    return paths
