"""A fit's ``report.html``: one self-contained page of the fit, made from the files of its output
folder: the overlay, the per-class masks and the loss plot (embedded as ``data:`` URIs), an
interactive 3D view of ``fit.glb`` (orbit and zoom, starting from the photo's viewpoint), the
per-class IoU per stage, the fitted parameters (β, a pose summary, the camera) and the seconds
per stage.

Nothing is fetched when the page is viewed, so it opens from disk (``file://``): the viewer
(three.js, vendored in ``fitting/assets/viewer/``, see its README) and the page's script
(``fitting/assets/report_viewer.js``) are inlined as plain scripts, the GLB as base64.
"""
from __future__ import annotations

import base64
import html
import json
import math
from importlib import resources
from pathlib import Path

import numpy as np

from dig_models.files import atomic_write

REPORT_HTML = "report.html"
VIEWER_LIBRARY = ("assets", "viewer", "three-viewer.min.js")
VIEWER_SCRIPT = ("assets", "report_viewer.js")
VIEW_BACKGROUND = (0x20, 0x26, 0x2E)  # the 3D view's clear colour (RGB), also its box's
VIEW_BOX_PX = (520, 620)  # the 3D view and the overlay fit in this box (width, height), the photo's shape
IMAGE_WIDTH_PX = {"masks.png": 240, "loss.png": 860}  # shown this wide (loss.png never enlarged)
PIXELATED = ("masks.png",)  # enlarged without smoothing (the fit's render resolution)
OUTPUT_FILES = ("body.obj", "upper.obj", "lower.obj", "upper_canonical.obj", "lower_canonical.obj", "params.json",
                "report.json", "overlay.png", "masks.png", "loss.png", "fit.glb", "canonical.glb")

STYLE = """
body { font: 14px sans-serif; margin: 1.2em 1.5em; color: #222; max-width: 1180px; }
h1 { font-size: 1.35em; margin: 0 0 .3em; } h2 { font-size: 1.05em; margin: 1.4em 0 .4em; }
.summary { margin: 0 0 1em; }
.row { display: flex; flex-wrap: wrap; gap: 18px; align-items: flex-start; margin-bottom: 14px; }
figure { margin: 0; } figcaption { font-size: 12px; color: #555; margin-top: 4px; max-width: 620px; }
figure img { display: block; background: #000; }
img.pixelated { image-rendering: pixelated; }
#view3d { background: rgb(%d, %d, %d); position: relative; overflow: hidden; }
#view3d canvas { display: block; cursor: grab; }
#view3d-status { position: absolute; left: 0; bottom: 0; color: #ddd; font-size: 12px; padding: 4px 6px;
  pointer-events: none; }
#view3d[data-state=failed] #view3d-status { color: #f88; bottom: auto; top: 0; padding: 1em; }
.controls { font-size: 12px; margin-top: 4px; } .controls label { margin-right: 10px; }
table { border-collapse: collapse; margin-bottom: .6em; }
td, th { border: 1px solid #ccc; padding: 3px 8px; text-align: right; font-variant-numeric: tabular-nums; }
th { background: #f3f3f3; } td.l, th.l { text-align: left; }
.mono { font-family: monospace; font-size: 12px; }
.files a { margin-right: 10px; }
""" % VIEW_BACKGROUND


def _script(parts: tuple[str, ...]) -> str:
    """The text of a script among the package's assets, checked to be safe inside ``<script>``."""
    text = resources.files("fitting").joinpath(*parts).read_text(encoding="utf-8")
    low = text.lower()
    if "</script" in low or "<!--" in low:
        raise ValueError(f"{'/'.join(parts)}: holds </script or <!--, which would end the inlined script")
    return text


def _data_uri(path: Path, mime: str) -> str:
    return f"data:{mime};base64," + base64.b64encode(path.read_bytes()).decode("ascii")


def _png_size(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG from its IHDR chunk."""
    head = path.read_bytes()[:24]
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def _num(v, digits: int = 3) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return html.escape(str(v))
    if isinstance(v, float) and not math.isfinite(v):
        return "–"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def _table(header: list[str], rows: list[list], left: int = 1) -> str:
    """An HTML table; the first ``left`` columns left-aligned; cells already HTML."""
    cls = lambda j: ' class="l"' if j < left else ""  # noqa: E731
    out = ["<table><tr>" + "".join(f"<th{cls(j)}>{h}</th>" for j, h in enumerate(header)) + "</tr>"]
    out += ["<tr>" + "".join(f"<td{cls(j)}>{c}</td>" for j, c in enumerate(r)) + "</tr>" for r in rows]
    return "".join(out) + "</table>"


def _iou_cell(v) -> str:
    if not isinstance(v, (int, float)) or not math.isfinite(v):
        return "–"
    hue = 120 * max(0.0, min(1.0, float(v)))  # red (0) to green (1)
    return f'<span style="background:hsl({hue:.0f},70%,85%);padding:0 4px">{v:.3f}</span>'


def view_size(aspect: float, box: tuple[int, int] = VIEW_BOX_PX) -> tuple[int, int]:
    """(width, height) CSS pixels of a picture of ``aspect`` (width / height) fitted into ``box``."""
    w, h = box[0], round(box[0] / aspect)
    if h > box[1]:
        w, h = round(box[1] * aspect), box[1]
    return w, h


def _figure(folder: Path, name: str, caption: str, size: tuple[int, int] | None = None) -> str:
    """A figure of the PNG ``folder/name`` as a data URI, shown at ``size`` (width, height; None:
    :data:`IMAGE_WIDTH_PX` wide) with ``caption`` (HTML) under it."""
    p = folder / name
    if not p.is_file():
        return f"<figure><figcaption>{html.escape(name)}: not written</figcaption></figure>"
    w, h = _png_size(p)
    if size is None:
        show_w = IMAGE_WIDTH_PX.get(name, w)
        show_w = show_w if name in PIXELATED else min(show_w, w)
        size = (show_w, round(h * show_w / w))
    cls = ' class="pixelated"' if name in PIXELATED else ""
    return (f'<figure id="fig-{p.stem}" style="width:{size[0]}px"><img{cls} src="{_data_uri(p, "image/png")}" '
            f'width="{size[0]}" height="{size[1]}" alt="{html.escape(name)}"><figcaption>{caption}</figcaption>'
            f"</figure>")


def _rotvec_text(rv) -> str:
    rv = np.asarray(rv, dtype=float)
    angle = float(np.linalg.norm(rv))
    if angle < 1e-9:
        return "0°"
    axis = rv / angle
    return f"{math.degrees(angle):.1f}° about ({axis[0]:+.2f}, {axis[1]:+.2f}, {axis[2]:+.2f})"


def pose_summary(pose, joint_names: list[str] | None = None) -> list[list[str]]:
    """Rows (what, value) summarising a pose of per-joint axis-angle vectors (J × 3, joint 0 the
    root): the root's rotation, the joints' mean and largest rotation, the five most rotated
    (by name when ``joint_names`` has one per joint, else by index in the pose)."""
    p = np.asarray(pose, dtype=float).reshape(-1, 3)
    rows = [["joints", str(len(p))], ["root (camera frame)", _rotvec_text(p[0])]]
    if len(p) > 1:
        angles = np.degrees(np.linalg.norm(p[1:], axis=1))
        top = np.argsort(-angles)[:5]
        named = joint_names is not None and len(joint_names) == len(p)
        label = (lambda k: html.escape(str(joint_names[k + 1]))) if named else (lambda k: f"#{k + 1}")
        rows += [["joint rotation, mean / max", f"{angles.mean():.1f}° / {angles.max():.1f}°"],
                 [f"most rotated joints{'' if named else ' (index in the pose)'}",
                  ", ".join(f"{label(k)} {angles[k]:.0f}°" for k in top)]]
    return rows


def _stage_order(d: dict) -> list[str]:
    from fitting.plots import STAGES

    return [s for s in STAGES if s in d] + [s for s in d if s not in STAGES]


def _iou_section(report: dict) -> str:
    per_stage = report.get("iou_per_stage") or {}
    final = report.get("iou") or {}
    classes = []
    for d in [*per_stage.values(), final]:
        classes += [c for c in d if c not in classes]
    rows = [[html.escape(s)] + [_iou_cell(per_stage[s].get(c)) for c in classes] for s in _stage_order(per_stage)]
    if final:
        rows.append(["<b>final</b> (output masks)"] + [_iou_cell(final.get(c)) for c in classes])
    if not rows:
        return "<p>no IoU recorded</p>"
    return _table(["at the end of"] + [html.escape(c) for c in classes], rows) + \
        '<p class="mono">per-class IoU of the fit\'s masks against the target (person: any class)</p>'


def _seconds_section(report: dict) -> str:
    sec = report.get("seconds") or {}
    stages = {k: v for k, v in sec.items() if not k.endswith("_s")}
    parts = {k[:-2]: v for k, v in sec.items() if k.endswith("_s") and k != "total_s"}
    out = _table(["stage", "seconds"], [[html.escape(k), _num(stages[k], 1)] for k in _stage_order(stages)] +
                 [["<b>total</b> (inputs to outputs)", _num(sec.get("total_s"), 1)]])
    if parts:
        out += _table(["component (summed over the fit)", "seconds"],
                      [[html.escape(k.replace("_", " ")), _num(v, 1)]
                       for k, v in sorted(parts.items(), key=lambda kv: -float(kv[1] or 0))])
    return out


def _params_section(params: dict, report: dict) -> str:
    body = params.get("body") or {}
    betas = body.get("betas") or []
    out = [f"<p>body model <b>{html.escape(str(params.get('body_model', '?')))}</b>; "
           f"translation (camera frame, m) {', '.join(f'{t:.3f}' for t in body.get('transl') or [])}</p>"]
    if betas:
        out.append(_table(["β"] + [str(i) for i in range(len(betas))], [["shape"] + [_num(b) for b in betas]]))
    if body.get("pose") is not None:
        out.append(_table(["pose", ""], pose_summary(body["pose"], params.get("joint_names")), left=2))
    cam = params.get("camera") or {}
    if cam:
        fov = 2 * math.degrees(math.atan(cam["height"] / (2 * cam["fy"]))) if cam.get("fy") else None
        keys = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k in cam]
        out.append(_table(["camera (px)"] + keys + ["vertical FOV (°)"],
                          [["fitted"] + [_num(cam[k], 1) for k in keys] + [_num(fov, 1)]]))
    garments = report.get("garments") or {}
    if garments:
        pen = report.get("interpenetration_pct") or {}
        rows = [[html.escape(g), str(len(v.get("z") or [])), _num(float(np.linalg.norm(v.get("z") or [0.0]))),
                 str(v.get("vertices", "–")), str(v.get("extractions", "–")), _num(pen.get(g), 2)]
                for g, v in garments.items()]
        out.append(_table(["garment", "latent dims", "|z|", "vertices", "extractions", "inside body (%)"], rows))
    facts = [("labels", report.get("labels_format")), ("labels file", params.get("labels_input")),
             ("garments fitted", ", ".join(report.get("garments_fitted") or []) or None),
             ("keypoints from", report.get("keypoints_from")), ("keypoint error (px)", report.get("keypoint_error_px")),
             ("pose space chosen", (report.get("pose_space") or {}).get("chosen")),
             ("limb flips kept", len(report.get("limb_flips") or [])), ("facing away", report.get("facing_away")),
             ("iterations", report.get("iterations")), ("render resolution", report.get("render_resolution")),
             ("crop (photo px)", report.get("crop")), ("fit", report.get("fit")), ("skinning", report.get("skinning"))]
    out.append(_table(["inputs and choices", ""], [[html.escape(k), _num(v, 2) if not isinstance(v, (list, dict))
                                  else html.escape(json.dumps(v))] for k, v in facts if v is not None], left=2))
    config = report.get("config") or {}
    if config:
        out.append("<details><summary>fit configuration</summary>" +
                   _table(["field", "value"], [[html.escape(k), html.escape(json.dumps(v))]
                                               for k, v in config.items()], left=2) + "</details>")
    return "".join(out)


def _view_section(folder: Path, params: dict, report: dict, colours: dict,
                  size: tuple[int, int]) -> tuple[str, str]:
    """(the view's markup, its scripts: the GLB, the camera, the viewer library and the page's
    script); the view ``size`` (width, height) CSS pixels."""
    glb = folder / "fit.glb"
    if not glb.is_file():
        return "<p>fit.glb not written: no 3D view</p>", ""
    classes = ["body"] + [g for g in report.get("garments") or {} if (folder / f"{g}.obj").is_file()]
    toggles = "".join(
        f'<label><input type="checkbox" data-node="{html.escape(c)}" checked> '
        f'<span style="color:rgb{tuple(colours.get(c, (90, 90, 90)))}">■</span> {html.escape(c)}</label>'
        for c in classes)
    camera = json.dumps(params.get("camera")).replace("</", "<\\/")
    markup = (f'<figure style="width:{size[0]}px"><div id="view3d" data-state="loading" '
              f'style="width:{size[0]}px;height:{size[1]}px"><div id="view3d-status">loading the 3D view…</div>'
              f'</div><div class="controls">{toggles}<button id="view3d-reset" type="button">photo view</button>'
              f"</div><figcaption>fit.glb: the fitted body and garments in the camera frame, first seen from the "
              f"fitted camera (the photo's view).</figcaption></figure>")
    scripts = (f'<script id="fit-glb" type="application/octet-stream">{base64.b64encode(glb.read_bytes()).decode()}'
               f"</script><script>window.DIG_CAMERA = {camera}; window.DIG_VIEW_SIZE = {list(size)};</script>"
               f"<script>{_script(VIEWER_LIBRARY)}</script><script>{_script(VIEWER_SCRIPT)}</script>")
    return markup, scripts


def report_html(folder: str | Path, colours: dict | None = None, title: str | None = None) -> str:
    """The page of the fit whose outputs are in ``folder`` (``report.json``, ``params.json``, the
    PNGs, ``fit.glb``; missing ones are said to be missing). ``colours``: class -> RGB (0..255)
    for the class toggles."""
    folder = Path(folder)
    read = lambda n: json.loads((folder / n).read_text()) if (folder / n).is_file() else {}  # noqa: E731
    report, params = read("report.json"), read("params.json")
    colours = colours or {}
    title = title or f"DIG fit: {folder.name}"
    iou = report.get("iou") or {}
    mean = report.get("mean_iou")
    total = (report.get("seconds") or {}).get("total_s")
    summary = (f"mean IoU <b>{_num(mean)}</b> ({', '.join(f'{html.escape(c)} {_num(v)}' for c, v in iou.items())}); "
               f"{_num(total, 1)} s; garments: {html.escape(', '.join(report.get('garments_fitted') or []) or 'none')}")
    files = "".join(f'<a href="{n}">{n}</a>' for n in OUTPUT_FILES if (folder / n).is_file())
    cam = params.get("camera") or {}
    if cam.get("width") and cam.get("height"):
        aspect = cam["width"] * cam.get("fy", 1.0) / (cam["height"] * cam.get("fx", 1.0))
    elif (folder / "overlay.png").is_file():
        aspect = (lambda wh: wh[0] / wh[1])(_png_size(folder / "overlay.png"))
    else:
        aspect = 1.0
    size = view_size(aspect)
    view, scripts = _view_section(folder, params, report, colours, size)
    parts = [
        f'<!DOCTYPE html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
        f"<style>{STYLE}</style></head><body>",
        f"<h1>{html.escape(title)}</h1><p class=\"summary\">{summary}</p>",
        '<div class="row" id="row-view">',
        view,
        _figure(folder, "overlay.png", "overlay.png: the fitted classes over the photo (or the target label map)",
                size),
        "</div>",
        '<div class="row" id="row-plots">',
        _figure(folder, "masks.png", "masks.png: rows body, upper, lower; columns target | fit | difference "
                                     "(red: missing, blue: extra), at the fit's render resolution"),
        _figure(folder, "loss.png", "loss.png: each loss term per iteration (stages marked) and each class's IoU "
                                    "at the end of each stage"),
        "</div>",
        "<h2>IoU per stage</h2>", _iou_section(report),
        "<h2>Fitted parameters</h2>", _params_section(params, report),
        "<h2>Seconds</h2>", _seconds_section(report),
        f'<h2>Files</h2><p class="files">{files}</p>',
        scripts,
        "</body></html>\n",
    ]
    return "\n".join(parts)


def write_report_html(folder: str | Path, colours: dict | None = None, title: str | None = None) -> Path:
    """``folder/report.html`` (:func:`report_html`), atomically; returns its path."""
    path = Path(folder) / REPORT_HTML
    atomic_write(path, report_html(folder, colours, title))
    return path
