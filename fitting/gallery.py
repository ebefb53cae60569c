"""`dig batch`'s ``DIR/index.html``: every item's overlay thumbnail with its per-class IoU and
seconds, worst (lowest mean IoU) first, and the failures with their one-line reason.

One static page that opens from disk: no scripts, no network, the pictures by relative link
(thumbnails in ``DIR/gallery/<item>.jpg``, each linking to the item's ``report.html``, or to its
``overlay.png`` where it has no report).
"""
from __future__ import annotations

import html
import math
import time
from pathlib import Path
from urllib.parse import quote

from dig_models.files import atomic_write
from fitting.labels import DIG_CLASSES
from fitting.report_html import REPORT_HTML

THUMB_PX = 256  # the thumbnails' longer side
GALLERY = "gallery"

STYLE = """
body { font: 14px sans-serif; margin: 1.5em; color: #222; }
h1 { font-size: 1.4em; } h2 { font-size: 1.1em; margin-top: 1.5em; }
.grid { display: flex; flex-wrap: wrap; gap: 12px; }
.card { width: 260px; border: 1px solid #ccc; border-radius: 4px; padding: 6px; background: #fafafa; }
.card img { width: 256px; height: auto; display: block; background: #000; }
.name { font-weight: bold; margin: 4px 0 2px; word-break: break-all; }
.nums { font-family: monospace; font-size: 12px; }
.bad { color: #b00; }
table { border-collapse: collapse; } td, th { border: 1px solid #ccc; padding: 3px 8px; text-align: left; }
"""


def mean_iou(iou: dict) -> float:
    """Mean of the per-class IoUs; NaN without any."""
    vals = [float(v) for v in iou.values()]
    return sum(vals) / len(vals) if vals else math.nan


def thumbnail(png: bytes, size: int = THUMB_PX) -> bytes:
    """JPEG bytes of ``png`` (an image file's bytes) with its longer side ``size`` pixels (never enlarged)."""
    import cv2
    import numpy as np

    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("not an image")
    h, w = img.shape[:2]
    s = min(1.0, size / max(h, w))
    if s < 1.0:
        img = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])
    if not ok:
        raise ValueError("could not encode the thumbnail")
    return buf.tobytes()


def write_thumbnail(out: Path, item: str, png: bytes) -> None:
    """``out/gallery/<item>.jpg`` from the overlay's bytes, atomically."""
    (out / GALLERY).mkdir(parents=True, exist_ok=True)
    atomic_write(out / GALLERY / f"{item}.jpg", thumbnail(png))


def _card(row: dict, classes) -> str:
    name, iou = row["item"], row.get("iou") or {}
    link = quote(name)
    target = f"{link}/{REPORT_HTML}" if row.get("report") else f"{link}/overlay.png"
    thumb = f'<a href="{target}"><img src="{GALLERY}/{link}.jpg" alt="{html.escape(name)}"></a>' \
        if row.get("thumbnail", True) else '<div class="bad">no overlay</div>'
    nums = " ".join(f"{c} {iou[c]:.3f}" for c in classes if c in iou)
    secs = row.get("seconds")
    return (f'<div class="card">{thumb}<div class="name"><a href="{link}/">{html.escape(name)}</a></div>'
            f'<div class="nums">mean IoU {mean_iou(iou):.3f}<br>{html.escape(nums)}<br>'
            f'{"" if secs is None else f"{float(secs):.1f} s"}</div></div>')


def gallery_html(rows: list[dict], classes=DIG_CLASSES, title: str = "dig batch") -> str:
    """The page of ``rows``: dicts with ``item``, ``status`` (``ok``, ``failed`` or ``pending``),
    ``iou`` ({class: IoU}), ``seconds``, ``error`` (a failure's line), ``thumbnail`` (False: none),
    ``report`` (True: the item has a ``report.html``)."""
    ok = sorted((r for r in rows if r["status"] == "ok"),
                key=lambda r: (math.isnan(m := mean_iou(r.get("iou") or {})), m, r["item"]))
    failed = [r for r in rows if r["status"] == "failed"]
    pending = [r for r in rows if r["status"] not in ("ok", "failed")]
    parts = [f"<!DOCTYPE html><html><head><meta charset=\"utf-8\"><title>{html.escape(title)}</title>"
             f"<style>{STYLE}</style></head><body><h1>{html.escape(title)}</h1>",
             f"<p>{len(ok)} ok, {len(failed)} failed, {len(pending)} pending; written "
             f"{time.strftime('%Y-%m-%d %H:%M:%S')}. Sorted by mean IoU, lowest first; "
             f"<a href=\"summary.csv\">summary.csv</a>.</p>"]
    if failed:
        parts.append("<h2>Failed</h2><table><tr><th>item</th><th>reason</th></tr>")
        parts += [f'<tr><td><a href="logs/{quote(r["item"])}.log">{html.escape(r["item"])}</a></td>'
                  f'<td class="bad">{html.escape(str(r.get("error") or ""))}</td></tr>' for r in failed]
        parts.append("</table>")
    if ok:
        parts.append('<h2>Fitted</h2><div class="grid">')
        parts += [_card(r, classes) for r in ok]
        parts.append("</div>")
    if pending:
        parts.append("<h2>Pending</h2><p>" + ", ".join(html.escape(r["item"]) for r in pending) + "</p>")
    parts.append("</body></html>\n")
    return "\n".join(parts)


def write_gallery(out: str | Path, rows: list[dict], classes=DIG_CLASSES) -> None:
    """``out/index.html`` of ``rows`` (:func:`gallery_html`), atomically; an ok item without a
    thumbnail gets one from ``out/<item>/overlay.png`` when that exists; an item with an
    ``out/<item>/report.html`` links to it."""
    out = Path(out)
    shown = []
    for r in rows:
        r = dict(r)
        r.setdefault("report", (out / r["item"] / REPORT_HTML).is_file())
        if r["status"] == "ok" and not (out / GALLERY / f"{r['item']}.jpg").is_file():
            try:
                write_thumbnail(out, r["item"], (out / r["item"] / "overlay.png").read_bytes())
            except (OSError, ValueError):
                r["thumbnail"] = False
        shown.append(r)
    atomic_write(out / "index.html", gallery_html(shown, classes))
