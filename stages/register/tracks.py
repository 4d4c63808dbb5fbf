"""COLMAP's feature tracks as independent evidence of a camera's pose: their
reprojection error at a pose, as the other cameras place the points, and the cameras
whose tracks disagree with their poses."""

from __future__ import annotations

from typing import Sequence

import numpy as np

from core.camera import Camera, project

from .conf import Conf


def track_px(camera: Camera, xyz: np.ndarray, uv: np.ndarray) -> float:
    """Median reprojection error (pixels) of world points xyz (N, 3) observed at uv (N, 2)
    by `camera`; a point behind the camera counts as infinitely far; nan with no points."""
    if len(xyz) == 0:
        return float("nan")
    x_cam = xyz @ camera.rotation.T + camera.translation
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.linalg.norm(project(camera.model, camera.params, x_cam) - uv, axis=-1)
    err = np.where((x_cam[:, 2] > 0) & np.isfinite(err), err, np.inf)
    return float(np.median(err))


def held_out_track_px(cameras: list[Camera], tracks: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> list[float]:
    """Per camera, the median reprojection error (pixels) of its feature tracks' points as
    the other cameras place them: each point seen by the camera and at least two others
    is triangulated from the others alone (linear DLT, Hartley and Zisserman 2003, 12.2,
    on normalized image coordinates) and projected into the camera. A camera's pose that
    the others' tracks do not confirm shows here even where a joint adjustment, whose
    points follow every camera, hides it. nan for a camera with no such point."""
    from core.camera import unproject

    n = len(cameras)
    if not tracks:
        return [float("nan")] * n
    length = max(len(t[1]) for t in tracks)
    P = np.stack([np.hstack([c.rotation, c.translation[:, None]]) for c in cameras])
    # Each observation as a normalized direction in its camera, so that the DLT rows are
    # those of an identity intrinsic matrix (distortion removed by the camera model).
    cams = np.full((len(tracks), length), -1, np.int64)
    rays = np.zeros((len(tracks), length, 2))
    for i, (_, c, uv) in enumerate(tracks):
        cams[i, :len(c)] = c
        for k in np.unique(c):
            sel = c == k
            d = unproject(cameras[k].model, cameras[k].params, uv[sel])
            rays[i, np.flatnonzero(sel)] = d[:, :2] / d[:, 2:3]
    errors = [[] for _ in range(n)]
    for j in range(length):
        for_k = cams[:, j]
        ok = (for_k >= 0) & (np.sum(cams >= 0, axis=1) >= 3)
        if not ok.any():
            continue
        idx = np.flatnonzero(ok)
        use = (cams[idx] >= 0) & (np.arange(length)[None, :] != j)
        Pk = P[np.maximum(cams[idx], 0)]  # (M, L, 3, 4)
        x, y = rays[idx, :, 0:1], rays[idx, :, 1:2]
        A = np.concatenate([x * Pk[:, :, 2] - Pk[:, :, 0], y * Pk[:, :, 2] - Pk[:, :, 1]], axis=1)
        A *= np.concatenate([use, use], axis=1)[..., None]
        X = np.linalg.svd(A)[2][:, -1]
        with np.errstate(divide="ignore", invalid="ignore"):
            X = X[:, :3] / X[:, 3:4]
        for m, i in enumerate(idx):
            k = int(for_k[i])
            uv = tracks[i][2][j]
            x_cam = cameras[k].rotation @ X[m] + cameras[k].translation
            if not np.all(np.isfinite(x_cam)) or x_cam[2] <= 0:
                errors[k].append(np.inf)
                continue
            errors[k].append(float(np.linalg.norm(project(cameras[k].model, cameras[k].params, x_cam[None])[0] - uv)))
    return [float(np.median(e)) if e else float("nan") for e in errors]


def feature_outliers(joint: dict, sfm_px: Sequence[float], conf: Conf) -> list[int]:
    """Cameras of a joint adjustment (indices) whose own feature tracks disagree with their
    poses: median reprojection above conf.max_feature_px_ratio times a noise level and
    above conf.min_feature_outlier_px. The noise level is the lower of the adjusted
    cameras' median and the SfM model's own (`sfm_px`, each camera's median at its SfM
    pose): the SfM model is the independent evidence, and a joint adjustment that leaves
    every camera's tracks far from where COLMAP fitted them is wrong everywhere, not
    nowhere (bench/README.md,
    "register: refusals")."""
    per_camera = np.asarray(joint.get("feature_px_median_per_camera", []), np.float64)
    if len(per_camera) == 0 or not np.any(np.isfinite(per_camera)):
        return []
    noise = float(np.nanmedian(per_camera))
    sfm = np.asarray(sfm_px, np.float64)
    if np.any(np.isfinite(sfm)):
        noise = min(noise, float(np.nanmedian(sfm[np.isfinite(sfm)])))
    if len(per_camera) < 3 and not np.any(np.isfinite(sfm)):
        return []
    limit = max(conf.max_feature_px_ratio * noise, conf.min_feature_outlier_px)
    return [int(k) for k in np.flatnonzero(np.nan_to_num(per_camera, nan=0.0) > limit)]
