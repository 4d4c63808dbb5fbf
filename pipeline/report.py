"""report.html: one self-contained page (images inlined as base64 PNG, no network) that
lets a reader judge a run.

It shows, from the files of a run directory (docs/DESIGN.md):
  - per view, the linearized photo, the re-rendering and their residual. Photo and
    render share one tone curve (a single exposure for every view, from the pooled
    99.5th luminance percentile of the photos, then the sRGB transfer function) so that
    brightness compares across images; the residual photo - render is a signed
    luminance map on a diverging colormap with one symmetric range for every view;
  - the lighting map (lighting.exr) and its SH approximation from lighting.json,
    under one tone curve;
  - BRDF lobe plots of material.json (matplotlib, Agg);
  - tables: the material with uncertainties and identifiability, the lighting, the
    registration residuals, the cameras, the stage times and every warning.

Every string from the run (photo names, warnings, option values) is escaped with
html.escape: a capture's file names are user input.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from core.errors import CaptureError
from core.files import atomic_path, read_exr, read_exr_header, read_json
from core.linear import LUMA_709
from stages.estimate.render import RENDER_STRIDE


@dataclass(frozen=True)
class ReportConf:
    """How report.html draws its images."""

    max_width: int = 360
    """Widest image in the page, in pixels; larger ones are area-averaged down by an integer factor."""
    white_percentile: float = 99.5
    """Luminance percentile of the pooled photos that maps to display white."""
    residual_percentile: float = 99.0
    """Percentile of |residual| (pooled over views) that sets the residual colormap's range."""
    lighting_width: int = 512
    """Width of the lighting images (height is half)."""
    max_samples_per_view: int = 1_000_000
    """Pixels per view (a regular stride) pooled for the white level and residual range:
    percentiles of a million values are stable to well below a display level."""


def esc(value: Any) -> str:
    """Any value as escaped HTML text (quotes too: it may land in an attribute)."""
    return html.escape(str(value), quote=True)


# ---------------------------------------------------------------------------
# Image kernels


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """Linear values in [0, 1] (any shape) -> sRGB-encoded [0, 1] (IEC 61966-2-1 eq. for the
    inverse EOTF: 12.92 x below 0.0031308, else 1.055 x^(1/2.4) - 0.055)."""
    x = np.clip(linear, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def tonemap(rgb: np.ndarray, white: float) -> np.ndarray:
    """(H, W, 3) linear radiance -> (H, W, 3) uint8 sRGB, with `white` (photo units) at 255."""
    if not (np.isfinite(white) and white > 0):
        white = 1.0
    scaled = np.nan_to_num(np.asarray(rgb, dtype=np.float64) / white, nan=0.0, posinf=1.0, neginf=0.0)
    return np.round(srgb_encode(scaled) * 255).astype(np.uint8)


def white_level(images: Iterable[tuple[np.ndarray, np.ndarray | None]], percentile: float) -> float:
    """The `percentile` of luminance over the valid pixels of every (rgb (H,W,3), mask (H,W) or None)."""
    values = []
    for rgb, mask in images:
        y = np.asarray(rgb[..., :3], dtype=np.float64) @ LUMA_709
        keep = np.isfinite(y) if mask is None else (mask & np.isfinite(y))
        values.append(y[keep])
    pooled = np.concatenate(values) if values else np.zeros(0)
    pooled = pooled[pooled > 0]
    return float(np.percentile(pooled, percentile)) if pooled.size else 1.0


def signed_colormap(values: np.ndarray, limit: float, mask: np.ndarray) -> np.ndarray:
    """(H, W) signed values -> (H, W, 3) uint8 on matplotlib's RdBu_r (blue negative, red
    positive), [-limit, limit] spanning the map; pixels outside `mask` are mid grey."""
    from matplotlib import colormaps

    limit = limit if (np.isfinite(limit) and limit > 0) else 1.0
    t = np.clip(0.5 + 0.5 * np.nan_to_num(values) / limit, 0.0, 1.0)
    rgb = colormaps["RdBu_r"](t)[..., :3]
    rgb[~mask] = 0.5
    return np.round(rgb * 255).astype(np.uint8)


def shrink(image: np.ndarray, max_width: int) -> np.ndarray:
    """(H, W, ...) -> area average over k x k blocks, k the smallest integer making W/k <= max_width."""
    k = max(1, math.ceil(image.shape[1] / max_width))
    if k == 1:
        return image
    h, w = (image.shape[0] // k) * k, (image.shape[1] // k) * k
    blocks = image[:h, :w].reshape(h // k, k, w // k, k, *image.shape[2:])
    return blocks.mean(axis=(1, 3))


def png_data_uri(image: np.ndarray) -> str:
    """(H, W, 3) uint8 RGB -> "data:image/png;base64,..." (PNG via OpenCV)."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise OSError("PNG encoding failed")
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def figure_data_uri(fig) -> str:
    """A matplotlib figure as an inline PNG data URI (closes the figure)."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _channels(image: np.ndarray, names: Sequence[str], wanted: Sequence[str]) -> np.ndarray | None:
    idx = [names.index(c) for c in wanted if c in names]
    return image[..., idx] if len(idx) == len(wanted) else None


def read_rgb_mask(path: Path, step: int = 1) -> tuple[np.ndarray, np.ndarray | None]:
    """An EXR's R, G, B channels (H, W, 3) and its mask channel (any of mask, A) as bool, or None;
    with `step` s > 1 every s-th pixel in rows and columns from 0 (a re-render's grid).
    Only the channels from R to the mask are read (a linear photo's variances are not)."""
    image, names, _ = read_exr(path, channels=("R", "G", "B", "mask", "A"), rows=slice(None, None, step))
    if not {"R", "G", "B"} <= set(names):
        image, names, _ = read_exr(path, rows=slice(None, None, step))
    image = image[:, ::step]
    rgb = _channels(image, names, ("R", "G", "B"))
    if rgb is None:
        rgb = image[..., :3] if image.shape[2] >= 3 else np.repeat(image[..., :1], 3, axis=2)
    mask = None
    for name in ("mask", "A"):
        if name in names:
            mask = image[..., names.index(name)] > 0.5
            break
    return rgb, mask


# ---------------------------------------------------------------------------
# Sections


def _img(uri: str, alt: str, caption: str = "", cls: str = "") -> str:
    cap = f"<figcaption>{esc(caption)}</figcaption>" if caption else ""
    return f'<figure><img class="{esc(cls)}" src="{uri}" alt="{esc(alt)}">{cap}</figure>'


def _missing(what: str, path: Path) -> str:
    return f'<p class="missing">{esc(what)}: not available ({esc(path.name)} not in the run directory)</p>'


def _fmt(x: Any) -> str:
    if isinstance(x, bool) or x is None:
        return esc(x)
    if isinstance(x, (int, np.integer)):
        return esc(int(x))
    if isinstance(x, (float, np.floating)):
        return esc(f"{float(x):.4g}")
    if isinstance(x, (list, tuple)):
        return "[" + ", ".join(_fmt(v) for v in x) + "]"
    if isinstance(x, dict):
        return esc(json.dumps(x, default=str))
    return esc(x)


def _table(header: Sequence[str], rows: Iterable[Sequence[Any]], raw_cols: Sequence[int] = ()) -> str:
    head = "".join(f"<th>{esc(h)}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{c if i in raw_cols else _fmt(c)}</td>" for i, c in enumerate(row)) + "</tr>"
        for row in rows
    )
    return f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _read(path: Path) -> Any:
    return read_json(path) if path.is_file() else None


def view_names(out_dir: Path) -> list[str]:
    """The views of a run: the stems of linear/*.exr (temporary files excluded)."""
    return sorted(p.stem for p in (out_dir / "linear").glob("*.exr") if not p.name.startswith("."))


@dataclass
class _ViewDigest:
    """What the report keeps of one view after reading it at full size: small images
    and strided samples, so that memory stays bounded by one view at a time."""

    photo: np.ndarray
    """(h, w, 3) the photo shrunk to the page."""
    luminance_sample: np.ndarray
    """Valid photo luminances (a regular stride of them), for the shared white level."""
    render: np.ndarray | None = None
    residual: np.ndarray | None = None
    """(h, w) shrunk luminance residual photo - render (0 off the object)."""
    on_object: np.ndarray | None = None
    """(h, w) bool, where the shrunk residual is mostly on valid object pixels."""
    abs_residual_sample: np.ndarray | None = None
    row: tuple | None = None
    """(view, pixels, RMS, RMS / mean %, mean) over every valid object pixel."""
    problem: str = ""


def _stride_sample(values: np.ndarray, max_count: int) -> np.ndarray:
    step = max(1, math.ceil(values.size / max_count))
    return values[::step]


def _digest_view(out_dir: Path, name: str, conf: ReportConf) -> _ViewDigest:
    path = out_dir / "estimate" / "render" / f"{name}.exr"
    # The photo on the re-render's grid: a large photo is re-rendered on every t-th pixel.
    step = int(read_exr_header(path)[2].get(RENDER_STRIDE, 1)) if path.is_file() else 1
    rgb, pmask = read_rgb_mask(out_dir / "linear" / f"{name}.exr", step)
    finite = np.all(np.isfinite(rgb), axis=-1)
    pvalid = finite if pmask is None else (pmask & finite)
    y = rgb.astype(np.float64) @ LUMA_709
    digest = _ViewDigest(photo=shrink(rgb, conf.max_width),
                         luminance_sample=_stride_sample(y[pvalid], conf.max_samples_per_view))
    if not path.is_file():
        digest.problem = f"no re-rendering (estimate/render/{name}.exr)"
        return digest
    render, rmask = read_rgb_mask(path)
    if render.shape != rgb.shape:
        digest.problem = (f"re-rendering of {name} is {render.shape[1]}x{render.shape[0]}, "
                          f"the photo {rgb.shape[1]}x{rgb.shape[0]}")
        return digest
    # The re-rendering is 0 off the object (DESIGN.md) unless it carries its own mask.
    valid = pvalid & (rmask if rmask is not None else np.any(render > 0, axis=-1))
    res = np.where(valid, y - render.astype(np.float64) @ LUMA_709, 0.0)
    digest.render = shrink(render, conf.max_width)
    digest.residual = shrink(res, conf.max_width)
    digest.on_object = shrink(valid.astype(np.float64), conf.max_width) > 0.5
    digest.abs_residual_sample = _stride_sample(np.abs(res[valid]), conf.max_samples_per_view)
    if valid.any():
        rms, mean = float(np.sqrt(np.mean(res[valid] ** 2))), float(np.mean(y[valid]))
        digest.row = (name, int(valid.sum()), rms, 100 * rms / mean if mean > 0 else float("nan"),
                      float(np.mean(res[valid])))
    return digest


def photos_section(out_dir: Path, conf: ReportConf) -> str:
    """Per view: photo, re-rendering and signed residual, under shared tone curves."""
    names = view_names(out_dir)
    if not names:
        return "<h2>Photos</h2>" + _missing("linearized photos", out_dir / "linear")
    digests = {n: _digest_view(out_dir, n, conf) for n in names}
    pooled = np.concatenate([d.luminance_sample for d in digests.values()])
    pooled = pooled[pooled > 0]
    white = float(np.percentile(pooled, conf.white_percentile)) if pooled.size else 1.0
    res_samples = [d.abs_residual_sample for d in digests.values() if d.abs_residual_sample is not None]
    pooled_res = np.concatenate(res_samples) if res_samples else np.zeros(0)
    limit = float(np.percentile(pooled_res, conf.residual_percentile)) if pooled_res.size else 1.0
    parts = [
        "<h2>Photos, re-renderings and residuals</h2>",
        f"<p>Photo and re-rendering share one tone curve: {esc(f'{white:.4g}')} photo units "
        f"(the {esc(conf.white_percentile)}th luminance percentile of all photos) map to white, "
        f"sRGB transfer. Residual = photo &minus; render, luminance, on the object only: red "
        f"positive, blue negative, full scale &plusmn;{esc(f'{limit:.4g}')} photo units (the "
        f"{esc(conf.residual_percentile)}th percentile of |residual| over all views); grey is off the object.</p>",
        colourbar(limit),
    ]
    rows = []
    for n, d in digests.items():
        figs = [_img(png_data_uri(tonemap(d.photo, white)), f"photo {n}", "linearized photo", "px")]
        if d.problem:
            figs.append(f'<p class="missing">{esc(d.problem)}</p>')
        else:
            figs.append(_img(png_data_uri(tonemap(d.render, white)), f"render {n}", "re-rendering", "px"))
            figs.append(_img(png_data_uri(signed_colormap(d.residual, limit, d.on_object)), f"residual {n}",
                             "residual", "px"))
        if d.row is not None:
            rows.append(d.row)
        parts.append(f'<div class="view"><h3>{esc(n)}</h3><div class="row">{"".join(figs)}</div></div>')
    if rows:
        parts.append("<h3>Residual per view (on the object)</h3>")
        parts.append(_table(("view", "pixels", "RMS (photo units)", "RMS / mean photo (%)", "mean (bias)"), rows))
    return "".join(parts)


def colourbar(limit: float) -> str:
    """The residual colormap as a strip labelled -limit, 0, +limit (photo units)."""
    strip = signed_colormap(np.repeat(np.linspace(-limit, limit, 256)[None, :], 14, axis=0), limit,
                            np.ones((14, 256), bool))
    return (f'<div class="bar"><span>&minus;{esc(f"{limit:.3g}")}</span>'
            f'<img src="{png_data_uri(strip)}" alt="residual colour scale"><span>0 in the middle</span>'
            f'<span>+{esc(f"{limit:.3g}")}</span></div>')


def lighting_section(out_dir: Path, conf: ReportConf) -> str:
    """The lighting map and its SH approximation, tone-mapped alike; the lighting table."""
    from core.reflect.latlong import downsample_latlong
    from core.reflect.sh import sh_render_latlong

    parts = ["<h2>Lighting</h2>"]
    info = _read(out_dir / "lighting.json")
    exr = out_dir / ((info or {}).get("envmap") or "lighting.exr")
    if not exr.is_file() or exr.resolve().parent != out_dir.resolve():
        exr = out_dir / "lighting.exr"
    w = conf.lighting_width
    images = []
    if exr.is_file():
        rgb, _ = read_rgb_mask(exr)
        small = downsample_latlong(np.maximum(rgb, 0), w // 2, w)
        images.append(("lighting map (lighting.exr)", small))
    else:
        parts.append(_missing("lighting map", exr))
    if info is not None and info.get("sh"):
        coeffs = np.asarray(info["sh"], dtype=np.float64)
        if coeffs.ndim == 2 and coeffs.shape[1] == 3:
            sh = sh_render_latlong(coeffs, w // 2, w)
            negative = float(np.mean(np.any(sh < 0, axis=-1)))
            images.append((f"SH approximation, order {info.get('sh_order', '?')} "
                           f"(negative values, {100 * negative:.0f}% of the sphere, shown black)", sh))
    elif info is None:
        parts.append(_missing("lighting.json", out_dir / "lighting.json"))
    if images:
        white = white_level(((im, None) for _, im in images[:1]), conf.white_percentile)
        parts.append(f"<p>Lat-long, +Z up, azimuth from +X towards +Y left to right (CAPTURE.md). "
                     f"One tone curve for both: {esc(f'{white:.4g}')} photo units to white.</p>")
        parts.append('<div class="row">' + "".join(
            _img(png_data_uri(tonemap(im, white)), cap, cap, "map") for cap, im in images) + "</div>")
    if info is not None:
        rows = [(k, info[k]) for k in ("estimated", "sh_order", "identifiable_order", "envmap") if k in info]
        if info.get("sh"):
            rows.append(("DC (L00, RGB)", info["sh"][0]))
        parts.append(_table(("lighting", "value"), rows))
    return "".join(parts)


def material_section(out_dir: Path) -> str:
    """The material table (value, standard error, identifiable) and its lobe plots."""
    m = _read(out_dir / "material.json")
    if m is None:
        return "<h2>Material</h2>" + _missing("material", out_dir / "material.json")
    unc, ident = m.get("uncertainty", {}), m.get("identifiable", {})
    rows = []
    for key in ("kd", "ks", "roughness", "ior"):
        if key in m:
            flag = ident.get(key)
            rows.append((key, m[key], "-" if unc.get(key) is None else unc[key],
                         "yes" if flag else "NO" if flag is False else "-"))
    parts = ["<h2>Material</h2>",
             f"<p>Model: <b>{esc(m.get('model', '?'))}</b>. "
             + ("Scale known (lighting given)." if m.get("scale_known") else
                "Lighting estimated: material and lighting share one unknown scale per colour channel, "
                "so kd and ks are measured only up to it.") + "</p>",
             _table(("parameter", "value", "standard error", "identifiable"), rows)]
    if m.get("kd_texture"):
        tex = out_dir / str(m["kd_texture"])
        if tex.is_file() and tex.resolve().parent == out_dir.resolve():
            rgb, _ = read_rgb_mask(tex)
            # Albedo 1 is display white: the texture is shown as reflectance, not radiance.
            parts.append(_img(png_data_uri(tonemap(rgb, 1.0)), "kd texture",
                              f"kd texture ({m['kd_texture']}), albedo 1 = white", "px"))
        else:
            parts.append(_missing("kd texture", tex))
    try:
        parts.append(_img(lobe_plot(m), "BRDF lobes", "BRDF in the plane of incidence"))
    except (ValueError, TypeError, KeyError, CaptureError) as exc:
        parts.append(f'<p class="missing">no lobe plot: {esc(exc)}</p>')
    return "".join(parts)


def lobe_plot(material: Mapping[str, Any]) -> str:
    """Polar lobes f(wi, wo) cos(theta_o) (luminance) in the plane of incidence for
    incidence 0, 30, 60 and 75 degrees, and f per RGB channel at 45 degrees on a log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from core.reflect.microfacet import Material, brdf_eval

    mat = Material(kd=tuple(material["kd"]), ks=tuple(material.get("ks", (0.0, 0.0, 0.0))),
                   roughness=float(material.get("roughness", 0.2)), ior=float(material.get("ior", 1.5)),
                   model=str(material.get("model", "lambert+beckmann")))
    theta_o = np.radians(np.linspace(-89.5, 89.5, 721))
    wo = np.stack([np.sin(theta_o), np.zeros_like(theta_o), np.cos(theta_o)], axis=-1)
    n = np.array([0.0, 0.0, 1.0])
    fig = plt.figure(figsize=(10, 4))
    ax = fig.add_subplot(1, 2, 1, projection="polar")
    ax.set_theta_zero_location("N")
    ax.set_thetamin(-90)
    ax.set_thetamax(90)
    for deg in (0, 30, 60, 75):
        t = np.radians(deg)
        wi = np.broadcast_to(np.array([-np.sin(t), 0.0, np.cos(t)]), wo.shape)
        f = brdf_eval(mat, n, wi, wo) @ LUMA_709
        ax.plot(-theta_o, f * np.cos(theta_o), label=f"incidence {deg} deg")
    ax.set_yticklabels([])  # radial labels collide with the legend; the scale is in the title
    ax.set_title(f"f cos(theta_o), luminance, radius to {ax.get_ylim()[1]:.3g} /sr")
    ax.legend(loc="lower left", fontsize=7)
    ax2 = fig.add_subplot(1, 2, 2)
    t = np.radians(45)
    wi = np.broadcast_to(np.array([-np.sin(t), 0.0, np.cos(t)]), wo.shape)
    f = brdf_eval(mat, n, wi, wo)
    for c, colour in enumerate(("tab:red", "tab:green", "tab:blue")):
        ax2.semilogy(np.degrees(theta_o), np.maximum(f[:, c], 1e-6), color=colour, label="RGB"[c])
    ax2.set_xlabel("theta_o (deg), mirror direction at +45")
    ax2.set_ylabel("f (1/sr)")
    ax2.set_title("incidence 45 deg")
    ax2.legend(fontsize=7)
    ax2.grid(True, which="both", alpha=0.3)
    fig.subplots_adjust(wspace=0.4)
    return figure_data_uri(fig)


def registration_section(out_dir: Path) -> str:
    """Registration residuals (register/register.json, pose/pose.json) and the cameras."""
    parts = ["<h2>Registration</h2>"]
    for stage, rel in (("pose", "pose/pose.json"), ("register", "register/register.json")):
        rec = _read(out_dir / rel)
        if rec is None:
            parts.append(_missing(f"{stage} record", out_dir / rel))
            continue
        result = rec.get("result", {})
        rows = [(k, v) for k, v in {**result.get("counts", {}), **result.get("metrics", {})}.items()
                if not isinstance(v, (dict, list))]
        parts.append(f"<h3>{esc(stage)}</h3>" + _table(("quantity", "value"), rows))
        if stage == "register":
            parts.append(symmetry_table(rec.get("ambiguity")))
    cams_path = out_dir / "cameras.json"
    cams = _read(cams_path)
    if isinstance(cams, list):
        rows = []
        for c in cams:
            R = np.asarray(c.get("R", np.eye(3)), dtype=np.float64)
            t = np.asarray(c.get("t", (0, 0, 0)), dtype=np.float64)
            centre = -R.T @ t if R.shape == (3, 3) and t.shape == (3,) else [float("nan")] * 3
            rows.append((c.get("photo"), c.get("registered"), c.get("model"),
                         f"{c.get('width')} x {c.get('height')}", list(np.round(centre, 4))))
        parts.append("<h3>cameras.json</h3>" + _table(("photo", "registered", "model", "size", "centre (world)"), rows))
    else:
        parts.append(_missing("cameras", cams_path))
    parts.append(alignment_table(_read(out_dir / "estimate" / "estimate.json")))
    return "".join(parts)


def symmetry_table(ambiguity: Any) -> str:
    """register.json's ambiguity record: per symmetric candidate registration its turn
    from the first, inlier fraction, silhouette agreement and the known lighting's two
    scores (shading R^2, view-dependent R^2), the chosen one marked, then why; '' without
    one."""
    if not isinstance(ambiguity, dict) or not isinstance(ambiguity.get("turns_deg"), list):
        return ""

    def column(key: str, k: int) -> Any:
        values = ambiguity.get(key)
        return round(values[k], 4) if isinstance(values, list) and k < len(values) else "-"

    chosen = ambiguity.get("chosen")
    rows = [("chosen" if k == chosen else "", round(turn, 1), column("inlier_fractions", k),
             column("silhouette_agreement", k), column("photometric_r2", k), column("view_dependent_r2", k))
            for k, turn in enumerate(ambiguity["turns_deg"])]
    status = "resolved" if ambiguity.get("resolved") else "not resolved: one was kept (see the warnings)"
    why = f" {esc(ambiguity['why'])}." if ambiguity.get("why") else ""
    return ("<h3>Symmetric alternatives (register)</h3><p>The object and context are symmetric: these "
            f"registrations fit the sparse points alike. The turn is {esc(status)}.{why}</p>"
            + _table(("", "turn (deg)", "inlier fraction", "silhouette agreement", "shading R^2",
                      "view-dependent R^2"), rows))


def alignment_table(estimate: Any) -> str:
    """The estimate's photometric alignment (estimate.json photo_alignment): per photo the
    shift's significance, its cross-validation gain and the shift applied; '' without one."""
    align = estimate.get("photo_alignment") if isinstance(estimate, dict) else None
    if not isinstance(align, dict) or not isinstance(align.get("test"), dict):
        return ""
    test, shifts = align["test"], align.get("shift_px") or {}
    rows = [(name, t, test.get("cv_gain", {}).get(name),
             "yes" if name in shifts and any(shifts[name]) else "no",
             [round(v, 3) for v in shifts[name]] if name in shifts else "-")
            for name, t in test.get("t", {}).items()]
    head = ("<h3>Photometric alignment (estimate)</h3><p>Each photo's sub-pixel shift against the fitted "
            f"model. {esc(test.get('rule', ''))}</p>")
    if not align.get("applied"):
        head += f"<p>Not applied: {esc(align.get('reason', ''))}.</p>"
    return head + _table(("photo", "|shift| / SE", "cross-validation gain", "shifted", "shift (row, col) px"), rows)


def stages_section(run: Mapping[str, Any] | None) -> str:
    """Stage times and memory from run.json, then every warning and error."""
    if run is None:
        return "<h2>Stages</h2><p class=\"missing\">run.json not available</p>"
    rows = []
    for name, s in run.get("stages", {}).items():
        computed = s.get("computed", {})
        rows.append((name, s.get("status"), s.get("wall_s"), computed.get("wall_s", "-"),
                     s.get("peak_rss_mb"), len(s.get("warnings", []))))
    parts = ["<h2>Stages</h2>",
             f"<p>Status: <b>{esc(run.get('status'))}</b>, started {esc(run.get('started'))}, "
             f"finished {esc(run.get('finished'))}. Peak memory: resident high-water mark per stage.</p>",
             _table(("stage", "status", "wall time (s)", "when computed (s)", "peak RSS (MB)", "warnings"), rows)]
    return "".join(parts)


def warnings_section(run: Mapping[str, Any] | None, out_dir: Path) -> str:
    """Every warning of the run: the stages' (run.json), the material's and the lighting's."""
    rows = [(w.split(": ", 1) + [""])[:2] for w in (run or {}).get("warnings", [])]
    for name in ("material.json", "lighting.json"):
        data = _read(out_dir / name)
        if isinstance(data, dict):
            rows.extend((name, w) for w in data.get("warnings", []))
    errors = [(e.get("stage"), e.get("type"), e.get("message")) for e in (run or {}).get("errors", [])]
    parts = [f"<h2>Warnings ({len(rows)})</h2>"]
    parts.append(_table(("from", "warning"), rows) if rows else "<p>None.</p>")
    if errors:
        parts.append(f"<h2>Errors ({len(errors)})</h2>" + _table(("stage", "type", "message"), errors))
    return "".join(parts)


CSS = """
body{font-family:system-ui,sans-serif;margin:1.5em;color:#222;max-width:1200px}
h1{font-size:1.5em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}
table{border-collapse:collapse;margin:.6em 0;font-size:.9em}
td,th{border:1px solid #ccc;padding:.25em .6em;text-align:left;vertical-align:top}
th{background:#f0f0f0}.row{display:flex;flex-wrap:wrap;gap:.8em}
figure{margin:0}figcaption{font-size:.8em;color:#555}img{display:block;max-width:100%}
.missing{color:#a33}.bar{display:flex;align-items:center;gap:.5em;font-size:.8em}
img.px{width:360px;max-width:30vw;image-rendering:pixelated}img.map{width:512px;max-width:45vw}
.view h3{margin:.8em 0 .3em}
"""


def build_report(out_dir: str | Path, conf: ReportConf = ReportConf()) -> str:
    """The report of run directory `out_dir` as one HTML string."""
    out_dir = Path(out_dir)
    if not out_dir.is_dir():
        raise CaptureError(f"{out_dir}: not a run directory; give the OUT of `python -m pipeline run`")
    run = _read(out_dir / "run.json")
    title = f"BRDF run: {Path((run or {}).get('capture') or out_dir.name).name}"
    body = [
        f"<h1>{esc(title)}</h1>",
        f"<p>Capture {esc((run or {}).get('capture', '?'))}; run directory {esc(out_dir.resolve())}; "
        f"pipeline {esc((run or {}).get('version', '?'))}.</p>",
        material_section(out_dir),
        lighting_section(out_dir, conf),
        photos_section(out_dir, conf),
        registration_section(out_dir),
        stages_section(run),
        warnings_section(run, out_dir),
    ]
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
            f"<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; img-src data:; "
            f"style-src 'unsafe-inline'\">"
            f"<title>{esc(title)}</title><style>{CSS}</style></head><body>{''.join(body)}</body></html>\n")


def write_report(out_dir: str | Path, conf: ReportConf = ReportConf()) -> Path:
    """Write OUT/report.html atomically; returns its path."""
    out_dir = Path(out_dir)
    text = build_report(out_dir, conf)
    path = out_dir / "report.html"
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path
