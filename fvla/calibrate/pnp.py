"""PnP on bearing vectors: a pose from unit rays (the fisheye model's unprojected pixels) to known
points, by OpenCV's PnP in a virtual pinhole that looks along the rays' mean direction, so that
rays past 90° from the optical axis work (undistorting to the fisheye's own pinhole folds them)."""

from __future__ import annotations

import cv2
import numpy as np

from fvla.calibrate import se3

_Z = np.array([0.0, 0.0, 1.0])


def virtual_pinhole(rays_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R_virt_cam, the rays in the virtual camera's frame): its axis along their mean."""
    R_virt_cam = se3.rotation_between(se3.normalize(rays_cam.mean(axis=0)), _Z)
    return R_virt_cam, rays_cam @ R_virt_cam.T


def is_planar(points: np.ndarray) -> bool:
    spread = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    return bool(spread[2] < 1e-6 * max(spread[0], 1e-12))


def pose_from_rays(rays_cam: np.ndarray, points_target: np.ndarray) -> np.ndarray | None:
    """T_cam_target from unit rays to target points (rays more than ~84° from their mean are
    left out). Planar targets use IPPE, others SQPnP; polished on the reprojection error."""
    R_virt_cam, q = virtual_pinhole(rays_cam)
    keep = q[:, 2] > 0.1  # within ~84° of the mean direction
    if keep.sum() < 4:
        return None
    xy = (q[keep, :2] / q[keep, 2:]).astype(np.float64)
    obj = points_target[keep].astype(np.float64)
    try:
        ok, rvec, tvec = cv2.solvePnP(obj, xy, np.eye(3), None,
                                      flags=cv2.SOLVEPNP_IPPE if is_planar(obj) else cv2.SOLVEPNP_SQPNP)
        if ok:  # polish on the reprojection error
            rvec, tvec = cv2.solvePnPRefineLM(obj, xy, np.eye(3), None, rvec, tvec)
    except cv2.error:
        return None
    if not ok:
        return None
    T_virt_target = se3.transform(cv2.Rodrigues(rvec)[0], tvec.ravel())
    return se3.transform(R_virt_cam.T, np.zeros(3)) @ T_virt_target


def pnp_on_rays(rays_cam: np.ndarray, points_obj: np.ndarray) -> list[np.ndarray]:
    """Every ``T_cam_obj`` candidate: IPPE's two solutions when the points are coplanar, SQPnP's
    one otherwise (empty when PnP fails or a ray lies more than ~84° from their mean)."""
    R_virt_cam, q = virtual_pinhole(rays_cam)
    if q[:, 2].min() < 0.1:  # not one small object
        return []
    xy = np.ascontiguousarray(q[:, :2] / q[:, 2:], dtype=np.float64)
    obj = np.ascontiguousarray(points_obj, dtype=np.float64)
    try:
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, xy, np.eye(3), None,
                                                 flags=cv2.SOLVEPNP_IPPE if is_planar(obj) else cv2.SOLVEPNP_SQPNP)
    except cv2.error:
        return []
    R_cam_virt = R_virt_cam.T
    return [se3.transform(R_cam_virt @ cv2.Rodrigues(r)[0], R_cam_virt @ t.ravel())
            for r, t in zip(rvecs[:n], tvecs[:n])]
