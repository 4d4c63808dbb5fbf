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
    the surface, to the photos whose shift is significant (align.shift_test). fixtures/default
    with COLMAP poses (rotation 0.056 deg median, 0.1-0.25 px on the object), 9 of 12 photos
    shifted: ks 6.7 -> 4.2 % off, ior -1.5 -> -0.96 %, roughness 0.39 -> 0.17 %, kd 0.20 %
    (all targets met; ks was the miss); on poses 1e-5 rad apart (another register run) ks 4.5 %.
    Truth poses: default 3 photos shifted (v04 by -0.3 px in rows, a consistent offset of that
    rendered photo or a misfit the test could not tell apart; not traced): ks 2.3 -> 2.0 %,
    ior -0.71 -> -0.62 %, roughness 0.42 -> 0.34 %; textured and bracket not aligned (their
    shifts do not predict across the surface: summed gains -0.089, -0.006), glossy_known,
    few_views, low_snr no significant shift: all five identical to no alignment. Costs one
    read of the photos, 1-4 linear re-solves, a started refit and the error bars again (3-4 s
    on fixtures/default beside a 7 s fit, 2 loaded cores)."""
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
    obliquely or half hidden). Measured with the real samples of fixtures/textured (truth poses)
    and their noise, on its texture shifted off the texel grid by (5, 3) and (11, 6) texture
    pixels and blurred as its photos are (Gaussian, 1 texture pixel: the best fit to their
    residuals): the box gave 1.55 and 1.63 % median per-texel error at the chosen 64 x 64, the
    affine 1.14 and 0.99 % (held-out RSS 16 % lower); at a fixed 32 x 32, 3.5 and 2.8 % against
    1.4 and 1.3 % (the box's robust weights keep each texel's majority patch). On
    fixtures/textured itself, whose patch edges all lie on texel borders, held-out photos keep
    the box (32 x 32 box 7.71e6 vs affine 7.83e6; 1.32 vs 1.89 %): the affine's slopes follow
    the blur across those borders, which the box's robust weights reject (bench texture_models)."""
    texture_footprint: bool = True
    """The texture pass may average each sample's texel regressors over its pixel's footprint on
    the surface (texture.texel_matrix, d uv / d pixel from gather's uv maps), so that pixels
    across a texel border see both albedos: the resolution and the in-texel model are chosen
    with footprints, then held-out photos choose between them and the pixel centres' uvs at
    that model (False: centres only). Footprints resolve a texture's edges but couple the
    texels, which costs variance when the texels are small (bench texture_models, the truth
    texture blurred and averaged over the same footprints): median per-texel error, footprint
    against centre, on fixtures/textured 0.92 against 1.33 % (32 box), the texture moved off
    the texel grid by (5, 3) and (11, 6) texture pixels 1.18 / 1.13 against 1.15 / 0.95 %
    (64 affine)."""
    min_texel_samples: int = 3
    """Texels with fewer samples take the mean albedo."""
    texture_samples_per_texel: int = 64
    """After the joint fit (on max_fit_samples, ~8 per texel), each texel's albedo is solved again
    with the specular parameters held, from up to this many of all the gathered samples on it
    (texture.texel_albedos), at a cost bounded by the texels (<= 65 k samples at 32 x 32).
    fixtures/textured (truth poses, before texture_footprint): median per-texel kd error 1.49 %
    without the pass, 1.32 % at 64, 1.22 % at 128, 1.18 % with all 135 k samples (0.92 % at 64
    with footprints); the error falls as 1/sqrt(samples) per texel
    (3.2 % under 50 samples, 0.6 % over 200). The box fit's reduced chi^2 (~58) is the texture
    inside the texels, not photo noise: against the truth texture at the gathered uvs the
    residuals are the noise's (MAD 0.8-1.1 sigma) more than 2 texture pixels from a patch edge,
    and within 1 pixel of one 23-28 % exceed 4 sigma (the photos' blur, ~1 texture pixel);
    removing the lobe shifts them by up to 0.7 % only where it is over 10 % of the radiance (1 %
    of the samples). The pass's cost is the forward model per sample (irradiance and the lobe at
    two roughnesses), so 64 keeps it bounded for 2 M-sample captures."""
    diffuse_order: int = 8
    """Highest SH order of the Lambertian unknown-lighting fit (l <= 1 and even l; only
    orders <= 2 are reported: the higher ones keep a sun's irradiance from biasing kd and
    the model choice, not to be read as lighting)."""
    radiometric_rel_se: float = 0.005
    """Relative standard uncertainty of the photo units and of the known lighting's scale
    together, a floor added in quadrature to kd's and ks's standard errors when the scale is
    known (a type-B uncertainty, no fit can see it: it scales every sample alike). The
    tests hold linearize within 1 % per pixel of the simulated camera's radiance, and the
    gathered radiance of fixtures/default is 0.36 % above Mitsuba's truth (kd +0.2-0.3 %,
    where the statistical errors alone were 0.03-0.15 %); a real capture's calibration
    (calib colour, flatfield, the map's own scale) is rarely better."""
    model_variance: bool = True
    """Weight the known-lighting fit and the Lambertian unknown-lighting fit by the photos'
    noise model at their prediction, not at the measured radiance
    (core.inverse.samples.NoiseModel: removes a low-SNR bias), when the samples' median
    relative variance exceeds `model_variance_min_rel`."""
    model_variance_min_rel: float = 1e-3
    """The bias of measured-variance weights is about the relative variance (-4 to -5 % on
    fixtures/low_snr, median 0.067); below 1e-3 (0.1 %, a fifth of the radiometric floor) the
    linear noise model's scatter costs more than it removes (fixtures/textured, 5.7e-4:
    per-texel kd 1.5 % with measured weights, 2.2 % with the model's)."""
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
    of normal maps; measured on a roughness-0.02 sphere at 0.0143 rad per pixel, the fit
    gave 0.0283, i.e. alpha_fit^2 = alpha^2 + 2 step^2 (9 of its standard errors off). At 3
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
    render: bool = True
    """Re-render every view from gather/maps for the report."""
    check_lobe: tuple[int, int] | None = (10, 16)
    """Lobe nodes of the second quadrature whose fit's difference is the systematic error term
    (see `quadrature_systematic`); None skips it."""
    min_lobe_over_basis: float = 1.5
    """Unknown lighting: roughness (radians of slope) below this many lighting-basis pixels is flagged."""
    unknown_roughness_rel_se: float = 0.085
    """Unknown lighting: the least relative standard error of roughness, a systematic floor
    for the lobe width's trade with the lighting basis's blockiness (the RMS error of the
    profile's roughness over synthetic spheres under sunset, courtyard and forest, bench/README.md
    "Unknown lighting over more maps and roughnesses"). The reported SE is the larger of it and
    the factorization's lighting-marginalized SE (profile_se: the profile's curvature and its
    jackknife over photo groups), which exceeds it where the capture's views move the lobe
    width more (bench/README.md "unknown_lobe"); added in quadrature to the fit's own SE."""
    max_unknown_reduced_chi2: float = 2.0
    """Unknown lighting: a factorization whose reduced chi^2 exceeds this leaves roughness (and
    ior) not determined: the lighting basis does not hold the light, and the lobe width absorbs
    the misfit. The synthetic spheres above under studio (sharp-edged area lights): reduced
    chi^2 2.2-3.3, roughness -3 to -26 % at 0.35-0.7; under sunset, courtyard, forest 0.85-1.05;
    fixtures/glossy_unknown (Mitsuba) 1.42."""
    check_samples: int = 1200
    """Samples (every k-th of the fit's) of the dense-quadrature check."""
    render_lobe: tuple[int, int] = (4, 6)
    """Lobe nodes (radial, azimuth) for the re-renders (cheaper than the fit's)."""
    render_max_pixels: int = 1_000_000
    """A view larger than this is re-rendered on every s-th pixel in rows and columns (s the
    smallest making it fit), each value held over its s x s block in the full-size EXR: the
    report shows views at most 360 px wide, and a 6 MP view rendered pixel by pixel took
    longer than its fit (bench stages --full)."""
    render_threads: int = 2
    """Views re-rendered at a time (threads: numpy releases the GIL in its loops). On 2 cores,
    glossy_unknown's 10 views took 4.6 s on one and 3.0 s on two, the pixels identical."""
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
