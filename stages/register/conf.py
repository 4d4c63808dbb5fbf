"""The register stage's options (one frozen dataclass: every field is a
capture.toml `[stages.register]` key and a `--set register.<name>=...` flag), their
choices and the named presets."""

from __future__ import annotations

from dataclasses import dataclass

from core.errors import CaptureError


@dataclass(frozen=True)
class Conf:
    """Options of the register stage."""

    min_track_length: int = 3
    """Register only sparse points seen in at least this many photos."""
    max_point_error_px: float = 1.5
    """Register only sparse points whose mean reprojection error is at most this (pixels)."""
    scale_factors: tuple[float, ...] = (0.5, 0.71, 1.0, 1.41, 2.0)
    """Multiples of the robust radius ratio tried as initial scales: the sparse points
    cover only the textured, visible parts of the surfaces, so their radius is a biased
    guess of the mesh's. Steps of sqrt 2: with steps of 2 a true scale between two
    factors can be out of every hypothesis' reach (bench/README.md, "register's options")."""
    target_samples: int = 20000
    """Uniform area samples of the object and context surfaces for the global step."""
    voxel_fraction: float = 0.03
    """FPFH voxel size, as a fraction of the scene's (object and context) bounding-box diagonal."""
    ransac_iterations: int = 200000
    """RANSAC trials per scale hypothesis (open3d stops earlier at 0.999 confidence)."""
    ransac_threads: int = 1
    """Threads of open3d's RANSAC (0: all cores). Its threads draw their samples from one
    shared generator, so on more than one the hypotheses follow the threads' scheduling
    and differ from run to run; on one they follow `seed`. The limit holds for the
    RANSAC call alone (the features and ray casting keep every core); its time is in
    bench/README.md ("pose")."""
    grid_rotations: int = 2000
    """Rotations tried per scale factor by the exhaustive global search (random, about
    19 degrees apart for 2000)."""
    grid_steps: int = 4
    """Least-squares similarity steps (scale, turn and shift) of each start of the
    exhaustive search towards the nearest surface, before it is scored. The turn is in
    the step because with steps of scale and shift alone a start must already be within
    a few degrees of the truth to reach it, which 2000 starts 19 degrees apart are not
    (bench/README.md, "register's options")."""
    grid_max_turn_deg: float = 10.0
    """The largest turn of one such step."""
    grid_points: int = 150
    """Sparse points (a fixed random subset) scored per rotation in the exhaustive search."""
    grid_keep: int = 8
    """Best distinct hypotheses of the exhaustive search refined by ICP."""
    fpfh: bool = True
    """Also try FPFH + RANSAC hypotheses (better on dense clouds, weak on sparse ones)."""
    icp_iterations: int = 300
    """Gauss-Newton iterations of the scaled ICP per hypothesis at most (it stops when
    converged; sliding along a flat card to its edges is slow)."""
    icp_points: int = 500
    """Sparse points (a fixed random subset) used to score hypotheses and symmetric turns."""
    alternative_iterations: int = 60
    """ICP iterations for each symmetric turn: a true symmetry fits at once."""
    inlier_fraction_of_size: float = 0.01
    """A point is an inlier within this distance of a surface, as a fraction of the object size."""
    min_inlier_fraction: float = 0.5
    """Refuse the registration below this fraction of sparse points on a surface."""
    max_rms_fraction: float = 0.006
    """Refuse the registration when the inliers' RMS distance exceeds this fraction of the object size."""
    min_object_points: int = 30
    """Check the object mesh on its own only when at least this many points lie in its region."""
    min_object_inlier_fraction: float = 0.5
    """Refuse when fewer of the points in the object's region (not on the context) lie on the object."""
    object_margin_fraction: float = 0.1
    """The object's region: its bounding box grown by this fraction of the object size."""
    min_object_in_view: float = 0.8
    """A registration is one in which at least this fraction of the posed photos see the
    object: its bounding sphere's centre projects inside the photo, in front of the
    camera, which stands outside the sphere. A photo of the object shows the object, and
    this holds whatever the props look like; a point cloud on flat cards alone fits them
    at many scales and places that put the object out of every photo."""
    on_ambiguity: str = "warn"
    """What to do when symmetric registrations fit equally and no known lighting tells
    them apart: "warn" (keep one, say so in the warnings and register.json) or "error"."""
    silhouette_margin: float = 0.25
    """Symmetric alternatives whose silhouette agreement is within this of the best one's
    stay candidates (the object's own symmetry); the others are ruled out. An object that
    is not itself symmetric shows its silhouette where one turn puts it, a symmetric one
    where all do (bench/README.md, "register's options")."""
    silhouette_radius_px: float = 5.0
    """Search radius of the silhouette agreement (pixels): wider than the poses' error
    before the edge refinement, narrower than a wrong turn's silhouette shift."""
    min_photometric_margin: float = 0.2
    """The known lighting must explain this much more of the object's shading (R^2) for
    the chosen symmetric alternative than for the next one: a textured object's unknown
    albedo pattern, which the shading fit cannot tell from light, narrows the margin of
    the right turn over a wrong one (bench/README.md, "register's options")."""
    min_photometric_r2: float = 0.7
    """... and explain at least this much of it (R^2) at all."""
    max_view_sign_p: float = 0.02
    """The view-dependent test decides when its best candidate fits better than the next
    in so many photos that a one-sided sign test gives at most this p: 9 of 10 photos,
    10 of 12, 6 of 6 (bench/README.md, "register's options")."""
    photometric_pixels: int = 19200
    """The lighting tests read each photo on every s-th pixel, s the smallest of at least 2
    that leaves at most this many pixels of a photo (a 320 x 240 photo's at s = 2, where the
    tests' thresholds were measured): they compare means over surface cells, which need no
    more, and on every second pixel of a 2000 px copy they cost minutes."""
    min_view_r2: float = 0.05
    """... and explains at least this much of the view-dependent variation: a matte
    object's photos vary with the view only by noise, exposure and registration errors,
    which a candidate could match consistently by chance (bench/README.md, "register's
    options")."""
    ambiguity_margin: float = 0.1
    """A symmetric alternative within this relative margin of the best inlier fraction
    makes the registration ambiguous (StageError), as the geometry cannot tell them apart."""
    pose_refinement: str = "edges"
    """Step 3 (see POSE_REFINEMENTS): "edges" fits each camera to the mesh edges in its
    photo, "surface" bundle-adjusts the poses with the surface-snapped points held
    fixed, "none" keeps COLMAP's poses under the similarity."""
    edge_iterations: int = 12
    """Gauss-Newton iterations of the edge refinement per camera."""
    edge_blur_px: float = 0.6
    """Gaussian blur (sigma, pixels of the photos register works on) before the edge searches. A
    wider blur merges each step with the texture and outlines beside it and moves its
    steepest point; a narrower one leaves the search the photos' noise
    (bench/README.md, "register's options")."""
    max_feature_px_ratio: float = 3.0
    """A camera whose median feature reprojection after the joint adjustment exceeds this
    many times the cameras' median (and min_feature_outlier_px) is fitted again from
    COLMAP's pose with a smoother coarse search, and left unregistered if it still does
    (`feature_outliers`)."""
    min_feature_outlier_px: float = 1.5
    """... and exceeds this many pixels."""
    edge_coarse_blur_px: float = 1.0
    """The blur (sigma, pixels) of the photos for the coarse half of each camera's edge
    fit, which pulls the edges in from edge_radius_px: on the sharper photo the nearest
    texture step holds the search, and a camera can settle degrees off at a fine RMS
    (bench/README.md, "register's options")."""
    edge_radius_px: float = 10.0
    """Initial search radius of the edge refinement, pixels of the photos register works on (COLMAP's copies' scale)."""
    joint_adjustment: bool = True
    """After the per-camera edge fits, adjust all poses and sparse points together (edges
    and COLMAP's feature tracks; see joint_edge_adjustment)."""
    joint_intrinsics: bool = True
    """When the pose stage self-calibrated the camera (or [camera] refine = true), refine
    the shared intrinsics in the joint adjustment too, against the mesh; calibrated
    intrinsics held fixed by pose stay fixed. COLMAP holds the principal point at the
    frame's centre and its radial term absorbs what the poses do not explain; the mesh
    fixes both (tests/test_register.py recovers the principal point on flat-shaded
    synthetic photos; bench/README.md, "register's options")."""
    joint_rounds: int = 8
    """Edge re-searches of the joint adjustment (bench/pose.py; bench/README.md,
    "register's options")."""
    joint_edge_sigma_px: float = 0.5
    """Noise of an edge offset in the joint adjustment (pixels): with the feature sigma,
    it sets how much the mesh's outlines count against COLMAP's tracks."""
    joint_feature_sigma_px: float = 1.0
    """Noise of a feature position in the joint adjustment (pixels): COLMAP's tracks on
    these small photos are biased at the half-pixel level, so weighting them more
    (0.2-0.5 px) makes the poses worse (bench/pose.py)."""
    edge_restart_deg: float = 0.3
    """After each camera's edge refinement, refine again from its pose turned by this
    much both ways about the image's two axes and keep the pose of least edge cost
    (`refine_camera_multistart`); 0: a single start."""
    edge_restart_radius_px: float = 3.0
    """Initial search radius of those restarts (pixels): they start near the pose."""
    edge_fine_px: float = 1.0
    """Tukey constant of the fine edge iterations (pixels): offsets beyond it are ignored."""
    min_contour_agreement: float = 0.5
    """Refuse the registration (wrong object mesh) when, in the median photo, fewer of the
    object's contour samples than this find an intensity edge within edge_fine_px."""
    max_edge_rms_px: float = 1.0
    """An edge refinement whose final RMS offset exceeds this is not used for that camera (warning)."""
    max_edge_turn_deg: float = 5.0
    """An edge fit that turns its camera further than this from its SfM pose (in the mesh
    frame) is not used for it: the SfM poses under the similarity are off by a degree or
    two at most where the similarity holds (bench/README.md, "register: refusals"), and
    a longer turn is a wrong basin of the edge search."""
    max_track_growth_px: float = 5.0
    """An edge fit is not used for its camera when the camera's own feature tracks (the SfM
    points under the similarity, held fixed) end more than this many pixels further from
    their observations at the fitted pose than at the SfM pose. A right fit moves them by
    the SfM model's small deformation against the mesh (a pixel or two), a wrong basin by
    the turn it makes (a degree is f / 57 px)."""
    max_intrinsics_change: float = 0.05
    """Self-calibrated intrinsics refined against the mesh are kept only when the principal
    point moves by at most this fraction of the image diagonal and the focal length by at
    most this fraction of itself."""
    max_centre_move_ratio: float = 3.0
    """After the joint adjustment, a camera whose centre moved from its SfM centre by more
    than this many times the cameras' median move (and min_centre_move_fraction) is fitted
    again (`centre_outliers`)."""
    min_centre_move_fraction: float = 0.02
    """... and by more than this fraction of the object size."""
    max_centre_move_fraction: float = 0.1
    """... or by more than this fraction of the object size, whatever the others' moves."""
    min_edge_fraction: float = 0.5
    """The registration holds only when at least this fraction of the posed cameras keep a
    pose fitted to the meshes' edges (the others are adjusted by their tracks alone)."""
    on_failure: str = "error"
    """When the registration does not hold (see min_edge_fraction): "error" (StageError with
    the numbers) or "similarity" (keep the SfM poses under the similarity, with a warning)."""
    seed: int = 0
    """Seed of the surface sampling and of RANSAC (deterministic runs)."""


POSE_REFINEMENTS = ("edges", "surface", "none")
"""Choices of Conf.pose_refinement."""

ON_FAILURE = ("error", "similarity")
"""Choices of Conf.on_failure."""

ON_AMBIGUITY = ("warn", "error")
"""Choices of Conf.on_ambiguity."""

PRESETS: dict[str, Conf] = {
    "default": Conf(),
    "fast": Conf(scale_factors=(0.71, 1.0, 1.41), target_samples=10000, ransac_iterations=50000),
    "no_refine": Conf(pose_refinement="none"),
    "surface_ba": Conf(pose_refinement="surface"),
    "edges_only": Conf(joint_adjustment=False),
}


def check_choices(conf: Conf) -> None:
    """CaptureError naming the option when a choice of `conf` is not one of its kind's."""
    if conf.pose_refinement not in POSE_REFINEMENTS:
        raise CaptureError(f"register option pose_refinement: {conf.pose_refinement!r} is not one of "
                           f"{', '.join(POSE_REFINEMENTS)}")
    if conf.on_ambiguity not in ON_AMBIGUITY:
        raise CaptureError(f"register option on_ambiguity: {conf.on_ambiguity!r} is not one of "
                           f"{', '.join(ON_AMBIGUITY)}")
    if conf.on_failure not in ON_FAILURE:
        raise CaptureError(f"register option on_failure: {conf.on_failure!r} is not one of {', '.join(ON_FAILURE)}")
