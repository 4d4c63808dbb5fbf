"""The estimate stage's options (Conf, with its parts' nested options) and presets."""

from __future__ import annotations

from dataclasses import dataclass, field


from core.inverse import forward
from core.inverse.brdf_fit import BrdfFitConf
from core.inverse.lighting_fit import LightingFitConf



LIGHTING_EXR_HEIGHT = 64
"""Rows of an estimated lighting.exr (the estimate's basis repeated up to it, or the SH
rendered at it)."""


@dataclass(frozen=True)
class Conf:
    """Options of the estimate stage."""

    max_fit_samples: int = 8000
    """Samples (stratified over photos) the nonlinear fit runs on; more only narrows error bars."""
    align_photos: bool = True
    """Known lighting: after the fit, align each photo to it by a sub-pixel image shift
    (core.inverse.align), read the samples again there and refit, the shifts'
    uncertainty marginalized into the error bars; applied when the shifts predict across
    the surface, to the photos whose shift is significant (align.shift_test). On by default
    because sub-pixel registration errors bias ks, ior and roughness, and the shifts mend
    them where they are significant while captures without such shifts are left as they
    were (bench/README.md, "estimate", "Photometric alignment", measures it). Costs one
    read of the photos, 1-4 linear re-solves, a started refit and the error bars again."""
    align_iterations: int = 4
    """Shift-and-re-solve rounds at most (the image gradient's noise attenuates each step)."""
    align_min_t: float = 3.0
    """Alignment is applied only when some photo's first shift exceeds this many of its standard errors."""
    align_tol_px: float = 0.02
    """Rounds stop when no photo's shift changes by more than this (pixels)."""
    align_max_px: float = 1.0
    """A photo whose shift exceeds this is left unshifted, with a warning: its registration is
    off by more than a sub-pixel correction should mend (and the patches hold 1 px)."""
    map_height: int = 256
    """Rows the known lighting map is downsampled to before the forward model (halving H while
    above): the finest level of the lobe nodes' prefiltered lookups, so it costs memory, not time."""
    sh_order: int = 8
    """Order of the SH coefficients written to lighting.json for known lighting."""
    texture_size: int = 32
    """Texels per side of the joint fit's albedo grid for textured objects (and of kd.exr when
    fewer than 3 photos leave no held-out choice)."""
    texture_sizes: tuple[int, ...] = (8, 16, 32, 64)
    """kd.exr resolutions the texture pass chooses among by held-out photos: finer resolves more
    of the texture, coarser averages more samples per texel."""
    texture_models: tuple[str, ...] = ("box", "affine")
    """In-texel albedo models (texture.TEXEL_MODELS) the texture pass chooses among by held-out
    photos at kd.exr's resolution (chosen first, by the box model: kd.exr holds one value per
    texel): box, the samples' weighted mean, or affine, plus slopes along u and v, whose
    intercept is the texel's area average however the samples crowd inside it (a texel seen
    obliquely or half hidden). Both are offered because neither wins everywhere: the affine
    is the better estimate when a texture's edges fall inside the texels, while where patch
    edges lie on texel borders its slopes follow the photos' blur across them, which the
    box's robust weights reject (bench/README.md, "estimate", "Textures", measures both;
    `python -m bench texture_models`)."""
    texture_footprint: bool = True
    """The texture pass may average each sample's texel regressors over its pixel's footprint on
    the surface (texture.texel_matrix, d uv / d pixel from gather's uv maps), so that pixels
    across a texel border see both albedos: the resolution and the in-texel model are chosen
    with footprints, then held-out photos choose between them and the pixel centres' uvs at
    that model (False: centres only). Footprints resolve a texture's edges but couple the
    texels, which costs variance when the texels are small, hence the held-out choice
    (bench/README.md, "estimate", "Pixel footprints", measures both; `python -m bench
    texture_models`)."""
    min_texel_samples: int = 3
    """Texels with fewer samples take the mean albedo."""
    texture_samples_per_texel: int = 64
    """After the joint fit (on max_fit_samples, ~8 per texel), each texel's albedo is solved again
    with the specular parameters held, from up to this many of all the gathered samples on it
    (texture.texel_albedos), at a cost bounded by the texels (<= 65 k samples at 32 x 32).
    The joint fit's few samples per texel leave the albedos noisy; the error falls as
    1/sqrt(samples) per texel, and the in-texel misfit is the texture and the photos' blur
    across patch edges, not photo noise (bench/README.md, "estimate", "Textures", measures
    both). The pass's cost is the forward model per sample (irradiance and the lobe at
    two roughnesses), so 64 keeps it bounded for 2 M-sample captures."""
    diffuse_order: int = 8
    """Highest SH order of the Lambertian unknown-lighting fit (l <= 1 and even l; only
    orders <= 2 are reported: the higher ones keep a sun's irradiance from biasing kd and
    the model choice, not to be read as lighting)."""
    radiometric_rel_se: float = 0.005
    """Relative standard uncertainty of the photo units and of the known lighting's scale
    together, a floor added in quadrature to kd's and ks's standard errors when the scale is
    known (a type-B uncertainty, no fit can see it: it scales every sample alike). The
    tests hold linearize within 1 % per pixel of the simulated camera's radiance, the
    gathered radiance of fixtures/default sits above Mitsuba's truth by more than the
    statistical errors alone (bench/README.md, "estimate", measures it), and a real capture's calibration
    (calib colour, flatfield, the map's own scale) is rarely better."""
    model_variance: bool = True
    """Weight the known-lighting fit and the Lambertian unknown-lighting fit by the photos'
    noise model at their prediction, not at the measured radiance
    (core.inverse.samples.NoiseModel: removes a low-SNR bias), when the samples' median
    relative variance exceeds `model_variance_min_rel`."""
    model_variance_min_rel: float = 1e-3
    """The bias of measured-variance weights is about the relative variance; below 1e-3 (0.1 %,
    a fifth of the radiometric floor) the linear noise model's scatter costs more than it
    removes (bench/README.md, "estimate", measures both sides)."""
    max_rel_se: float = 0.1
    """A parameter whose relative standard error exceeds this is reported as not identifiable."""
    max_rel_se_ior: float = 0.05
    """ior is reported only with a relative standard error below this."""
    max_ks_ior_corr: float = 0.995
    """ior is not identifiable when |corr(ks_c, ior)| exceeds this (only ks x F0(ior) is measured)."""
    min_lobe_over_pixel: float = 3.0
    """Roughness is reported only if it exceeds this many times the median change of the
    surface normal across one pixel (gather/maps). Within a pixel's footprint the normals
    spread, which widens the observed lobe: slope variances add, as in Toksvig's filtering
    of normal maps: alpha_fit^2 = alpha^2 + 2 step^2, which a fit on a sphere whose lobe is
    narrower than its pixels' normal change confirms (bench/README.md, "estimate", measures it). At 3
    steps that widening is 12 % of the fitted value, flagged; above, the same widening
    (alpha_fit - sqrt(alpha_fit^2 - 2 step^2)) is added in quadrature to the standard
    error."""
    min_grazing_deg: float = 60.0
    """ior is determined only if some view is at least this far from the normal."""
    held_ior: float = 1.5
    """The ior reported where the photos do not determine it (a typical dielectric: glass 1.5,
    plastics and varnishes 1.45-1.6). Only ks x F0(ior) is measured then, so ks is reported as
    that product over F0 at this ior, with its standard error at the ior held."""
    max_ks: float = 1.0
    """With the photo units known, ks at the held ior may not exceed this (a specular albedo
    above 1 reflects more than arrives); the held ior is raised until it does not."""
    near_field: bool = True
    """Light the samples by gather's near field too (core.inverse.forward.NearField): the
    radiance the photos measured on the context surfaces an occluded direction hits, and the
    object's own (one bounce) where it hits the object. False is the distant-only model, in
    which an occluded direction is dark (bench/README.md "Near-field light" compares them)."""
    bounce_rounds: int = 1
    """Where occluded directions hit the object itself: fits whose radiance fills those
    directions before the final fit (each starts from the previous one's object radiance)."""
    near_rounds: int = 1
    """Unknown lighting: rounds of the near field's scale into the lighting's gauge (the
    measured near field is in photo units, the estimated lighting in its gauge), each a
    factorization of the photos less the near field's share at the last round's scale."""
    near_scale_joint: bool = True
    """Unknown lighting: each round's scale is solved jointly with the distant lighting
    (core.inverse.lighting_fit.joint_near_scale); false fits it to what the distant-only fit
    leaves over, which the distant lighting has mostly taken up (bench/README.md
    "nearfield" compares them)."""
    render: bool = True
    """Re-render every view from gather/maps for the report."""
    check_lobe: tuple[int, int] | None = (10, 16)
    """Lobe nodes of the second quadrature whose fit's difference is the systematic error term
    (see `quadrature_systematic`); None skips it."""
    unknown_roughness_rel_se: float = 0.085
    """Unknown lighting: the least relative standard error of roughness, a systematic floor
    for the lobe width's trade with the lighting basis's blockiness (the RMS error of the
    profile's roughness over synthetic spheres under sunset, courtyard and forest, bench/README.md
    "Unknown lighting over more maps and roughnesses"). The reported SE is the larger of it and
    the factorization's lighting-marginalized SE (profile_se: the profile's curvature and its
    jackknife over photo groups), which exceeds it where the capture's views move the lobe
    width more (bench/README.md "unknown_lobe"); added in quadrature to the fit's own SE.
    Lobes narrower than 1.5 basis pixels are judged by this SE too: over roughness 0.15-0.25
    it covers the truth as it does over wider lobes (bench/README.md "unknown_lobe", "Narrow
    lobes")."""
    max_unknown_reduced_chi2: float = 2.0
    """Unknown lighting: a factorization whose reduced chi^2 exceeds this leaves roughness
    not determined: the lighting basis does not hold the light, and the lobe width absorbs
    the misfit. The threshold separates the synthetic spheres above under studio's
    sharp-edged area lights, whose roughness is far off, from those under smoother maps and
    from fixtures/glossy_unknown (bench/README.md, "estimate", "Unknown lighting over more
    maps and roughnesses", measures them)."""
    check_samples: int = 1200
    """Samples (every k-th of the fit's) of the dense-quadrature check."""
    render_lobe: tuple[int, int] = (4, 6)
    """Lobe nodes (radial, azimuth) for the re-renders (cheaper than the fit's)."""
    render_max_pixels: int = 250_000
    """A view's map grid larger than this is re-rendered on every s-th node in rows and columns
    (s the smallest making it fit), each value held over its s x s block: the report shows
    views at most 360 px wide (this is 600 x 400 at 3:2), and a view rendered node by node
    takes longer than its fit (bench/README.md, "stages", full size, measures it)."""
    render_threads: int = 2
    """Views re-rendered at a time (threads: numpy releases the GIL in its loops); the pixels do
    not depend on it (bench/README.md, "estimate", "The report's re-renders", measures the time)."""
    forward: forward.ForwardConf = field(default_factory=forward.ForwardConf)
    """Resolution of the forward model used by the fit."""
    fit: BrdfFitConf = field(default_factory=BrdfFitConf)
    """Search ranges and robust weighting of the BRDF fit."""
    lighting: LightingFitConf = field(default_factory=LightingFitConf)
    """Angular basis and regularization of the lighting fit (unknown lighting)."""
    seed: int = 0
    """Seed of the stratified fit subsample."""


PRESETS: dict[str, Conf] = {
    "default": Conf(),
    "fast": Conf(max_fit_samples=3000, map_height=32, forward=forward.ForwardConf(lobe_radial=4, lobe_azimuth=6)),
    "full": Conf(max_fit_samples=30000, forward=forward.ForwardConf(lobe_radial=10, lobe_azimuth=16)),
}
