"""Reading the pose stage's COLMAP model (the sparse points that register, each image's
feature tracks, the scale register works at) and writing its cameras into cameras.json
entries."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.camera import Camera, check_model
from core.capture import Capture


def copy_scale(pose: dict) -> int:
    """The factor f by which register reduces the photos and the model, read from
    pose.json: COLMAP's copies' (`colmap_scale`, core.copies) where pose wrote its model in
    the linear photos' pixels, else 1 (a model in the PNG copies' own pixels, or photos
    that were not reduced). Register then fits its edges at the resolution SfM matched
    on, whatever the camera's size."""
    cam = pose.get("camera", {})
    f = int(cam.get("colmap_scale", 1))
    return f if f > 1 and int(cam.get("width", 0)) != int(cam.get("colmap_width", 0)) else 1


def reliable_points(recon, min_track: int, max_error_px: float) -> tuple[np.ndarray, np.ndarray]:
    """The sparse points (N, 3) seen in at least `min_track` photos with a mean
    reprojection error of at most `max_error_px` (on repetitive texture, bricks or
    tiles, wrong matches make short tracks with large errors, far from any surface),
    and the mean unit direction (N, 3) from each point towards the cameras that see it:
    a surface is seen from the side its outward normal points to."""
    centres = {im.image_id: np.asarray(im.projection_center()) for im in recon.images.values() if im.has_pose}
    pts, views = [], []
    for p in recon.points3D.values():
        if p.track.length() < min_track or p.error > max_error_px:
            continue
        rays = np.array([centres[e.image_id] for e in p.track.elements if e.image_id in centres]) - p.xyz
        v = (rays / np.linalg.norm(rays, axis=-1, keepdims=True)).sum(axis=0)
        pts.append(p.xyz)
        views.append(v / max(np.linalg.norm(v), 1e-30))
    return np.array(pts, dtype=np.float64).reshape(-1, 3), np.array(views, dtype=np.float64).reshape(-1, 3)


def camera_tracks(recon) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per registered image id of a COLMAP reconstruction: `camera_tracks_of` that image."""
    return {img.image_id: camera_tracks_of(recon, img) for img in recon.images.values() if img.has_pose}


def camera_tracks_of(recon, img) -> tuple[np.ndarray, np.ndarray]:
    """The world points (N, 3) of one COLMAP image's feature tracks and the pixels (N, 2)
    where it observed them."""
    ids = [(p.point3D_id, p.xy) for p in img.points2D if p.has_point3D()]
    xyz = np.array([recon.points3D[i].xyz for i, _ in ids], np.float64).reshape(-1, 3)
    return xyz, np.array([xy for _, xy in ids], np.float64).reshape(-1, 2)


def cameras_from_reconstruction(recon, pose: dict, capture: Capture) -> list[Camera]:
    """One cameras.json entry per capture view, in full-sensor pixels, from a
    reconstruction already in the mesh frame; views COLMAP did not register get
    registered: false (and the shared intrinsics)."""
    cam_info = pose["camera"]
    downscale = float(cam_info.get("downscale", 1.0))
    by_name = {img.name: img for img in recon.images.values()}
    views = {v["view"]: v for v in pose["views"]}
    out = []
    for view in capture.views:
        entry = views.get(view.name)
        img = by_name.get(entry["image"]) if entry else None
        if img is not None and img.has_pose:
            cam = recon.cameras[img.camera_id]
            model, params = cam.model.name, list(cam.params)
            pose_ = img.cam_from_world()
            R, t = pose_.rotation.matrix(), np.asarray(pose_.translation)
            registered = True
        else:
            model, params = cam_info["model"], list(cam_info["params"])
            R, t, registered = np.eye(3), np.zeros(3), False
        check_model(model, params, f"camera of {view.photo}")
        lin = Camera(view.photo, model, int(cam_info["width"]), int(cam_info["height"]), params,
                     np.asarray(R).tolist(), np.asarray(t).tolist(), registered)
        full = lin.scaled(1.0 / downscale) if downscale != 1.0 else lin
        full.width, full.height = int(cam_info["full_width"]), int(cam_info["full_height"])
        out.append(full)
    return out


@dataclass(frozen=True)
class SfmViews:
    """The posed photos of a COLMAP model, in its own frame: world-to-camera rotations R
    (M, 3, 3) and translations t (M, 3), and each one's camera model, parameters and size."""

    R: np.ndarray
    t: np.ndarray
    models: tuple[str, ...]
    params: tuple[tuple[float, ...], ...]
    sizes: tuple[tuple[int, int], ...]
    """(width, height) per photo."""

    @classmethod
    def of(cls, recon) -> "SfmViews":
        imgs = [img for _, img in sorted(recon.images.items()) if img.has_pose]
        poses = [img.cam_from_world() for img in imgs]
        cams = [recon.cameras[img.camera_id] for img in imgs]
        return cls(np.array([p.rotation.matrix() for p in poses]).reshape(-1, 3, 3),
                   np.array([np.asarray(p.translation) for p in poses]).reshape(-1, 3),
                   tuple(c.model.name for c in cams), tuple(tuple(float(x) for x in c.params) for c in cams),
                   tuple((int(c.width), int(c.height)) for c in cams))

    def object_in_view(self, sim, centre: np.ndarray, radius: float) -> float:
        """The fraction of the photos that see the object's bounding sphere (centre (3,),
        radius, mesh frame) under the similarity `sim` (SfM -> mesh): its centre in front
        of the camera, further than the radius, and projecting inside the photo."""
        from core.camera import project

        if len(self.R) == 0:
            return 1.0
        o = sim.R.T @ (np.asarray(centre, np.float64) - sim.t) / sim.scale
        x = np.einsum("mij,j->mi", self.R, o) + self.t
        seen = 0
        for k in range(len(self.R)):
            if not x[k, 2] > radius / sim.scale:
                continue
            u, v = project(self.models[k], list(self.params[k]), x[k][None])[0]
            w, h = self.sizes[k]
            seen += bool(0 <= u < w and 0 <= v < h)
        return seen / len(self.R)
