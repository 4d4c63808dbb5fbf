"""Every input of a capture read and checked before any stage runs.

load_capture checks capture.toml and that the files it names exist; this reads them:
the meshes, the lighting map and the poses file, each with the reader its stage uses, so
that a bad input is a CaptureError naming the file in seconds, not after linearize, pose
and register have run. (The known material is read by load_capture itself; the photos
are opened first thing by linearize; each calib/ folder is checked by its calib module's
`validate`.)

`python -m pipeline run` and every `python -m pipeline <stage>` call these through
pipeline.run.validate_inputs after loading the capture.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .capture import Capture
from .errors import CaptureError


def validate_mesh(path: Path, what: str) -> None:
    """A mesh the stages can ray-cast: triangles read (core.raycast.load_mesh checks
    non-empty, finite vertices and usable normals), every face index naming a vertex,
    and a surface of non-zero area."""
    from .raycast import load_mesh

    mesh = load_mesh(path)
    faces, n = mesh.faces, len(mesh.vertices)
    if faces.min() < 0 or faces.max() >= n:
        bad = int(np.sum(np.any((faces < 0) | (faces >= n), axis=1)))
        raise CaptureError(f"{path}: {bad} of {len(faces)} faces of the {what} name vertices that do not exist "
                           f"(the mesh has {n}); re-export it")
    v = mesh.vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    if not np.any(area > 0):
        raise CaptureError(f"{path}: every face of the {what} has zero area (all its vertices coincide or are "
                           f"collinear); re-export it")


def validate_envmap(path: Path, scale: float) -> None:
    """The lighting map as estimate and register read it: readable, 2:1, finite."""
    from .reflect.latlong import load_envmap

    load_envmap(path, scale)


def validate_poses(capture: Capture) -> None:
    """The [poses] cameras.json: its schema (core.camera.load_cameras) and one camera
    for every photo of the capture."""
    from .camera import load_cameras

    cams = load_cameras(capture.poses)
    given = {c.photo for c in cams}
    missing = [v.photo for v in capture.views if v.photo not in given]
    if missing:
        raise CaptureError(
            f"{capture.poses}: no camera for photo(s) {', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}; "
            f"give one entry per photo, with \"photo\" as the path relative to the capture directory")
    for c in cams:
        if c.width <= 0 or c.height <= 0:
            raise CaptureError(f"{capture.poses}: camera for {c.photo} has a non-positive image size")


def validate_capture(capture: Capture) -> None:
    """Read every input of `capture` once; CaptureError naming the first bad file."""
    validate_mesh(capture.mesh, "object mesh")
    for path in capture.context:
        validate_mesh(path, "context mesh")
    if capture.envmap is not None:
        validate_envmap(capture.envmap, capture.conf.lighting.scale)
    if capture.poses is not None:
        validate_poses(capture)
