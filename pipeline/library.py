"""A batch's library: LIBRARY/library.json and LIBRARY/index.html, one row per capture.

A row is what a reader of a material library looks for first: the capture, its status (and
its error when it failed), its time, the material with its uncertainties and identifiability
flags, a thumbnail of its first photo and the link to its report.html. library.json holds
the rows as data, index.html as a page (the thumbnail and report links relative to
LIBRARY, so the folder can be moved whole). Both are rewritten atomically after each
capture finishes, so an interrupted batch leaves the rows of what it finished.
"""

from __future__ import annotations

import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

from core.errors import CaptureError
from core.files import atomic_path, read_json, write_json
from .report import esc, read_rgb_mask, shrink, tonemap, white_level

if TYPE_CHECKING:
    from .batch import Entry, Failure

THUMBNAIL = "thumbnail.png"
THUMBNAIL_WIDTH = 160
"""Pixels across a thumbnail: a row of the index stays one line of text high or so."""
THUMBNAIL_PERCENTILE = 99.5
"""Luminance percentile of the photo mapped to white (report.html's choice)."""

MATERIAL_KEYS = ("model", "kd", "ks", "roughness", "ior", "uncertainty", "identifiable",
                 "scale_known", "kd_texture", "warnings")
"""material.json's keys copied into a row (CAPTURE.md's, plus the warnings)."""


def _read(path: Path) -> Any:
    try:
        return read_json(path) if path.is_file() else None
    except CaptureError:
        return None


def write_thumbnail(out: Path) -> Path | None:
    """OUT/thumbnail.png: the first view of OUT/linear/ (by name), tone-mapped and reduced
    to at most THUMBNAIL_WIDTH pixels across. None when linearize wrote nothing."""
    import cv2

    views = sorted((out / "linear").glob("*.exr"))
    if not views:
        return None
    rgb, mask = read_rgb_mask(views[0])
    image = tonemap(shrink(rgb, THUMBNAIL_WIDTH), white_level([(rgb, mask)], THUMBNAIL_PERCENTILE))
    ok, buf = cv2.imencode(".png", image[..., ::-1].copy())
    if not ok:
        raise OSError(f"{out / THUMBNAIL}: PNG encoding failed")
    path = out / THUMBNAIL
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.tobytes())
    return path


def pending_row(entry: "Entry", out: Path) -> dict[str, Any]:
    """A capture not finished in this batch yet; what an earlier batch left, if anything."""
    row = capture_row(entry, out, None)
    row["status"] = "pending"
    return row


def capture_row(entry: "Entry", out: Path, failure: "Failure | None") -> dict[str, Any]:
    """The capture's row, from its run directory and its failure (None: it completed)."""
    run = _read(out / "run.json") or {}
    material = _read(out / "material.json") if failure is None else None
    stages = run.get("stages", {})
    status = "complete" if failure is None and run.get("status") == "complete" else "failed"
    error = None
    if failure is not None:
        error = {"stage": failure.stage, "type": failure.type, "message": failure.message,
                 "internal": failure.internal}
    elif status == "failed":
        error = {"stage": "batch", "type": "", "internal": False,
                 "message": f"{out / 'run.json'}: status {run.get('status')!r}, not complete"}
    rel = out.name
    return {
        "name": entry.name,
        "data": str(entry.data),
        "options": {"preset": entry.preset, "set": list(entry.sets), "skip_bad": entry.skip_bad,
                    "export": entry.export},
        "status": status,
        "error": error,
        "wall_s": run.get("total_wall_s"),
        # What the results cost when they were computed (a skipped stage's own run).
        "computed_wall_s": round(sum((s.get("computed") or s).get("wall_s") or 0.0
                                     for s in stages.values()), 3) if stages else None,
        "finished": run.get("finished"),
        "warnings": len(run.get("warnings", [])),
        "material": {k: material[k] for k in MATERIAL_KEYS if k in material} if material else None,
        "thumbnail": f"{rel}/{THUMBNAIL}" if (out / THUMBNAIL).is_file() else None,
        "report": f"{rel}/report.html" if (out / "report.html").is_file() else None,
        "run": f"{rel}/run.json" if (out / "run.json").is_file() else None,
    }


def write_library(library: Path, catalog: Path, rows: Sequence[dict[str, Any]]) -> None:
    """LIBRARY/library.json and LIBRARY/index.html from `rows`, atomically."""
    now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    counts = {s: sum(r["status"] == s for r in rows) for s in ("complete", "failed", "pending")}
    write_json(library / "library.json", {"catalog": str(catalog), "updated": now, "counts": counts,
                                          "captures": list(rows)})
    with atomic_path(library / "index.html") as tmp:
        tmp.write_text(index_html(library, catalog, rows, now, counts), encoding="utf-8")


def _num(x: Any) -> str:
    if isinstance(x, (list, tuple)):
        return "[" + ", ".join(_num(v) for v in x) + "]"
    if isinstance(x, float):
        return f"{x:.4g}"
    return str(x)


def material_cell(material: dict[str, Any] | None) -> str:
    """The material's values, each with its standard error and, where the data do not
    determine it, the flag; the shared scale when the lighting was estimated."""
    if not material:
        return ""
    unc = material.get("uncertainty") or {}
    ident = material.get("identifiable") or {}
    parts = [f"<b>{esc(material.get('model'))}</b>"]
    for key in ("kd", "ks", "roughness", "ior"):
        if key not in material:
            continue
        se = f" &plusmn; {esc(_num(unc[key]))}" if unc.get(key) is not None else ""
        flag = "" if ident.get(key, True) else ' <span class="flag">not identifiable</span>'
        parts.append(f"{key} = {esc(_num(material[key]))}{se}{flag}")
    if material.get("kd_texture"):
        parts.append(f"kd texture: {esc(material['kd_texture'])}")
    if material.get("scale_known") is False:
        parts.append('<span class="flag">scale unknown</span> (lighting estimated: one scale per '
                     'channel is shared with it)')
    return "<br>".join(parts)


CSS = ("body{font-family:sans-serif;margin:1.5em}table{border-collapse:collapse}"
       "td,th{border:1px solid #ccc;padding:4px 8px;vertical-align:top;text-align:left}"
       ".flag{color:#a40}.failed{color:#b00}.pending{color:#666}.complete{color:#060}"
       "img{display:block}td.err{max-width:40em;font-size:90%}")


def index_html(library: Path, catalog: Path, rows: Sequence[dict[str, Any]], now: str,
               counts: dict[str, int]) -> str:
    """The index page: one table row per capture (links relative to LIBRARY)."""
    body = []
    for r in rows:
        thumb = (f'<img src="{esc(r["thumbnail"])}" alt="{esc(r["name"])}">'
                 if r.get("thumbnail") else "")
        report = f'<a href="{esc(r["report"])}">report</a>' if r.get("report") else ""
        err = r.get("error")
        status = f'<span class="{esc(r["status"])}">{esc(r["status"])}</span>'
        if err:
            status += f'<br><span class="err">{esc(err["stage"])}: {esc(err["message"])}</span>'
        wall = r.get("wall_s")
        computed = r.get("computed_wall_s")
        time_cell = "" if wall is None else f"{wall:.1f} s"
        if computed is not None and wall is not None and computed > wall + 0.05:
            time_cell += f"<br>({computed:.1f} s computed)"
        body.append(f"<tr><td>{thumb}</td><td><b>{esc(r['name'])}</b><br>{esc(r['data'])}</td>"
                    f"<td class=\"err\">{status}</td><td>{material_cell(r.get('material'))}</td>"
                    f"<td>{esc(r.get('warnings', 0))}</td><td>{time_cell}</td>"
                    f"<td>{report}</td></tr>")
    summary = ", ".join(f"{n} {s}" for s, n in counts.items() if n)
    return ("<!DOCTYPE html><html><head><meta charset=\"utf-8\">"
            "<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'self'; "
            "style-src 'unsafe-inline'\">"
            f"<title>material library: {esc(library.name)}</title><style>{CSS}</style></head><body>"
            f"<h1>Material library {esc(library.name)}</h1>"
            f"<p>Catalog {esc(catalog)}; {esc(summary)}; updated {esc(now)}. Data: "
            f"<a href=\"library.json\">library.json</a>.</p>"
            "<table><thead><tr><th>photo</th><th>capture</th><th>status</th><th>material</th>"
            "<th>warnings</th><th>time</th><th>report</th></tr></thead><tbody>"
            + "".join(body) + "</tbody></table></body></html>\n")
