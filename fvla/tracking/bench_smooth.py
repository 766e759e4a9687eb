"""``fvla-track bench-smooth``: the GTSAM smoother against the per-frame poses it starts from and
against a filterpy constant-velocity Kalman filter with an RTS smoother on those same poses, on
the synthetic episodes of ``fvla-track bench`` (their detections are made once and reused).

Errors on frames with a tag facing the camera (``gtsam``: the frames it trusts, as track.csv
has them; ``gtsam_untrusted_too``: every frame it gives a pose; ``gtsam_fixed_lag``: the causal
mode, 1 s lag); then gaps cut on purpose (every detection
removed over 0.25, 0.5 and 1 s windows where the gripper was tracked, smoother and filter both
told to bridge up to 1 s) and the median error inside them; and the smoother's time against the
detect stage's. Prints one JSON line.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from filterpy.kalman import KalmanFilter

from fvla.calibrate import se3
from fvla.collect.ingest import read_index
from fvla.config import changed_settings
from fvla.tracking.bench import SETUPS, Setup, _truth, accuracy, detected_session, pose_errors
from fvla.tracking.smooth import episode_inputs
from fvla.tracking.smoother import SmoothConfig, segments_of, smooth_gripper, track_gripper_fixed_lag

GAPS_S = (1.0, 0.5, 0.25)  # cut in this order, longest first while the episode has room


def kalman_rts(stamps_ns: np.ndarray, poses: dict[int, np.ndarray], max_gap_s: float,
               position_sigma_m: float = 0.002, rotation_sigma_rad: float = 0.01,
               accel_psd: tuple[float, float] = (2.0, 20.0)) -> dict[int, np.ndarray]:
    """The baseline: per segment, a constant-velocity Kalman filter (filterpy) on the position
    and on the rotation vector relative to the segment's first rotation, then its RTS smoother;
    frames without a pose inside a segment are predicted. ``accel_psd``: (linear, angular)."""
    out: dict[int, np.ndarray] = {}
    for first, last in segments_of(sorted(poses), stamps_ns, max_gap_s):
        R0 = poses[first][:3, :3]
        kf = KalmanFilter(dim_x=12, dim_z=6)
        kf.H = np.zeros((6, 12))
        kf.H[:3, :3] = kf.H[3:, 6:9] = np.eye(3)
        kf.R = np.diag([position_sigma_m ** 2] * 3 + [rotation_sigma_rad ** 2] * 3)
        z0 = _measurement(poses[first], R0)
        kf.x = np.concatenate((z0[:3], np.zeros(3), z0[3:], np.zeros(3)))
        kf.P = np.diag([position_sigma_m ** 2] * 3 + [1.0] * 3 + [rotation_sigma_rad ** 2] * 3 + [10.0] * 3)
        xs, Ps, Fs, Qs = [], [], [], []
        previous = z0[3:]
        for k in range(first, last + 1):
            dt = max((stamps_ns[k] - stamps_ns[max(k - 1, first)]) * 1e-9, 1e-6)
            F, Q = np.eye(12), np.zeros((12, 12))
            for block, q in ((0, accel_psd[0]), (6, accel_psd[1])):
                F[block:block + 3, block + 3:block + 6] = dt * np.eye(3)
                Q[block:block + 3, block:block + 3] = q * dt ** 3 / 3 * np.eye(3)
                Q[block:block + 3, block + 3:block + 6] = Q[block + 3:block + 6, block:block + 3] = q * dt ** 2 / 2 * np.eye(3)
                Q[block + 3:block + 6, block + 3:block + 6] = q * dt * np.eye(3)
            if k > first:
                kf.predict(F=F, Q=Q)
            if k in poses:
                z = _measurement(poses[k], R0, previous)
                previous = z[3:]
                kf.update(z)
            xs.append(kf.x.copy())
            Ps.append(kf.P.copy())
            Fs.append(F)
            Qs.append(Q)
        smoothed, _, _, _ = kf.rts_smoother(np.array(xs), np.array(Ps), np.array(Fs), np.array(Qs))
        for k, x in zip(range(first, last + 1), smoothed):
            out[k] = se3.transform(R0 @ se3.rotation_from_rotvec(x[6:9]), x[:3])
    return out


def _measurement(T: np.ndarray, R0: np.ndarray, near: np.ndarray | None = None) -> np.ndarray:
    """Position and the rotation vector of R0ᵀR, taken on the branch nearest ``near`` (so that
    it does not jump by 2π where the angle passes π)."""
    w = se3.rotvec_from_rotation(R0.T @ T[:3, :3])
    if near is not None and np.linalg.norm(w) > 1e-9:
        axis = w / np.linalg.norm(w)
        candidates = [w + 2 * np.pi * n * axis for n in (-1, 0, 1)]
        w = min(candidates, key=lambda c: float(np.linalg.norm(c - near)))
    return np.concatenate((T[:3, 3], w))


def gap_windows(frames: list[int], stamps_ns: np.ndarray, rng: np.random.Generator) -> dict[float, list[list[int]]]:
    """Windows of the lengths in GAPS_S in turn, over tracked frames (the frames on either side
    tracked too), a second or more apart."""
    tracked = set(frames)
    t = (stamps_ns - stamps_ns[0]) * 1e-9
    out: dict[float, list[list[int]]] = {g: [] for g in GAPS_S}
    k, t_next = 0, 1.0
    while True:
        start = int(np.searchsorted(t, t_next + rng.uniform(0, 0.5)))
        length = GAPS_S[k % len(GAPS_S)]
        window = [j for j in range(start, len(t)) if t[j] - t[start] < length]
        if not window or window[-1] >= len(t) - 1:
            return out
        if all(j in tracked for j in (start - 1, *window, window[-1] + 1)):
            out[length].append(window)
            k += 1
        t_next = t[window[-1]] + 1.0


def bench_smooth_setup(setup: Setup, episodes: int, seconds: float, cache: Path, settings: SmoothConfig) -> dict:
    d = detected_session(cache, setup, episodes, seconds, "work-smooth")
    folder, work, camera, grippers, detect_s = d.folder, d.work, d.camera, d.grippers, d.seconds
    config = replace(settings, mode="batch")
    gap_config = replace(config, max_gap_s=max(GAPS_S) + 0.1)  # a 1 s window leaves 1 s + a frame between detections
    rng = np.random.default_rng(0)
    est = {"per_frame": {}, "kalman_rts": {}, "gtsam": {}, "gtsam_untrusted_too": {}, "gtsam_fixed_lag": {}}
    gap_err = {m: {g: [] for g in GAPS_S} for m in ("kalman_rts", "gtsam")}
    truth, sigma_mm = {}, {}
    smooth_s = 0.0
    for record in read_index(work):
        ep = record.episode
        truth.update(_truth(folder, ep))
        stamps, corners, seeds = episode_inputs(work / ep, camera, grippers)
        for g in grippers:
            started = time.perf_counter()
            result = smooth_gripper(camera, g, stamps, corners[g.name], seeds[g.name], config)
            smooth_s += time.perf_counter() - started
            for f in result.frames:
                if f.T_cam_gripper is not None:
                    est["gtsam_untrusted_too"][(ep, f.frame, g.name)] = f.T_cam_gripper
                    sigma_mm[(ep, f.frame, g.name)] = f.pos_sigma_mm
                    if f.trusted:
                        est["gtsam"][(ep, f.frame, g.name)] = f.T_cam_gripper
            for f in track_gripper_fixed_lag(camera, g, stamps, corners[g.name], seeds[g.name],
                                             replace(config, mode="fixed_lag")).frames:
                if f.T_cam_gripper is not None and f.trusted:
                    est["gtsam_fixed_lag"][(ep, f.frame, g.name)] = f.T_cam_gripper
            for k, T in seeds[g.name].items():
                est["per_frame"][(ep, k, g.name)] = T
            for k, T in kalman_rts(stamps, seeds[g.name], config.max_gap_s).items():
                est["kalman_rts"][(ep, k, g.name)] = T
            # gaps cut on purpose
            windows = gap_windows(sorted(seeds[g.name]), stamps, rng)
            cut = {k for ws in windows.values() for w in ws for k in w}
            kept_corners = {k: c for k, c in corners[g.name].items() if k not in cut}
            kept_seeds = {k: T for k, T in seeds[g.name].items() if k not in cut}
            bridged = smooth_gripper(camera, g, stamps, kept_corners, kept_seeds, gap_config).frames
            filtered = kalman_rts(stamps, kept_seeds, gap_config.max_gap_s)
            for length, ws in windows.items():
                for w in ws:
                    for k in w:
                        T_true = truth[(ep, k, g.name)][0]
                        if bridged[k].T_cam_gripper is not None:
                            gap_err["gtsam"][length].append(pose_errors(bridged[k].T_cam_gripper, T_true)[0])
                        if k in filtered:
                            gap_err["kalman_rts"][length].append(pose_errors(filtered[k], T_true)[0])
    visible = {k: v for k, v in truth.items() if v[1] > 0}
    within = [pose_errors(T, truth[k][0])[0] < 2 * sigma_mm[k] for k, T in est["gtsam_untrusted_too"].items()
              if k in visible]
    return {
        "video": f"{camera.width}x{camera.height}", "tag_mm": setup.tag_mm, "episodes": episodes,
        **{m: accuracy(e, visible) for m, e in est.items()},
        "gap_median_mm": {m: {str(g): (round(float(np.median(v)), 3) if v else None) for g, v in d.items()}
                          for m, d in gap_err.items()},
        "gap_frames": {str(g): len(v) for g, v in gap_err["gtsam"].items()},
        "gtsam_errors_within_2_sigma": round(float(np.mean(within)), 3),
        "smooth_s": round(smooth_s, 2), "detect_s": round(detect_s, 2),
        "smooth_vs_detect_time": round(smooth_s / detect_s, 3),
    }


def main_bench_smooth(episodes: int, seconds: float, cache: Path, setups: str = "all",
                      config: SmoothConfig = SmoothConfig()) -> dict:
    """Every setup (or those named in ``setups``); ``config`` is the smoother's (its batch and
    fixed-lag modes both run; the settings it changes from the defaults are printed)."""
    chosen = [s for s in SETUPS if setups == "all" or s.name in setups.split(",")]
    result = {"bench": "track-smooth", "cpu_cores": os.cpu_count(),
              "targets": {"median_mm": 0.5, "p95_mm": 2.0, "median_deg": 0.2, "gap_0.5_median_mm": 5.0,
                          "smooth_vs_detect_time": 0.2},
              "settings": changed_settings(config),
              **{s.name: bench_smooth_setup(s, episodes, seconds, cache, config) for s in chosen}}
    print(json.dumps(result), flush=True)
    return result
