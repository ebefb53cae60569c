"""A fit's report.html: self-contained (nothing fetched, the GLB, the viewer and the pictures
inlined), and, in headless Chromium (WebGL through SwiftShader), a page whose 3D view and
pictures are drawn."""
from __future__ import annotations

import base64
import html.parser
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from fitting.report import write_outputs
from fitting.report_html import REPORT_HTML, VIEW_BACKGROUND, VIEWER_LIBRARY, pose_summary
from tests.test_report_outputs import CAM, IOU_PER_STAGE, box, fake_result

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "tshirt_trousers"
IMAGES = ("overlay.png", "masks.png", "loss.png")
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
# XML namespace names in the viewer library: identifiers, never fetched
NAMESPACE_URL = "http://www.w3.org/"


class Page(html.parser.HTMLParser):
    """The page's src/href attributes, its <img> tags and its scripts' texts by id."""

    def __init__(self):
        super().__init__()
        self.links, self.images, self.scripts, self._script = [], {}, {}, None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.links += [a[k] for k in ("src", "href") if k in a]
        if tag == "img":
            self.images[a["alt"]] = a
        if tag == "script":
            assert a.get("type") in (None, "application/octet-stream"), f"script of type {a.get('type')}"
            self._script = a.get("id", f"#{len(self.scripts)}")
            self.scripts[self._script] = ""

    def handle_data(self, data):
        if self._script is not None:
            self.scripts[self._script] += data

    def handle_endtag(self, tag):
        if tag == "script":
            self._script = None


def parse(path: Path) -> Page:
    page = Page()
    page.feed(path.read_text(encoding="utf-8"))
    return page


def check_self_contained(out: Path) -> Page:
    """The checks that need no browser, on the output folder ``out`` of a fit."""
    path = out / REPORT_HTML
    text = path.read_text(encoding="utf-8")
    urls = re.findall(r"https?://[^\s\"'<>)\\]*", text)
    assert all(u.startswith(NAMESPACE_URL) for u in urls), sorted(set(urls))[:5]
    page = parse(path)
    for link in page.links:  # a data: URI or a file of the folder
        assert link.startswith("data:") or (out / link).is_file(), link
    assert base64.b64decode(page.scripts["fit-glb"]) == (out / "fit.glb").read_bytes()  # the real GLB
    library = (ROOT / "fitting" / Path(*VIEWER_LIBRARY)).read_text(encoding="utf-8")
    assert any(s == library for s in page.scripts.values())  # the vendored three.js, inlined whole
    assert any("GLTFLoader" in s and "OrbitControls" in s and "fit-glb" in s for s in page.scripts.values())
    for name in IMAGES:
        src = page.images[name]["src"]
        assert src.startswith("data:image/png;base64,")
        assert base64.b64decode(src.split(",", 1)[1]) == (out / name).read_bytes()
    return page


def test_report_html_is_self_contained(tmp_path):
    out = tmp_path / "out"
    write_outputs(out, fake_result(), "anny", box([0, 0, 0], 1)[1], {}, {}, None, (CAM.width, CAM.height))
    check_self_contained(out)
    text = (out / REPORT_HTML).read_text(encoding="utf-8")
    assert "<title>DIG fit: out</title>" in text  # named after the output folder, not its temporary one
    for s, ious in IOU_PER_STAGE.items():  # the IoU per stage, every stage and class
        assert f">{s}</td>" in text and all(f"{v:.3f}</span>" in text for v in ious.values())
    assert "vertical FOV" in text and f"{CAM.fx:.1f}" in text and "β" in text
    assert (out / REPORT_HTML).stat().st_size < (out / "fit.glb").stat().st_size * 4 / 3 + 1_500_000


def test_pose_summary():
    pose = np.zeros((4, 3))
    pose[0] = [np.pi, 0, 0]
    pose[2] = [0, 0, np.pi / 2]
    rows = dict(pose_summary(pose))
    assert rows["joints"] == "4" and rows["root (camera frame)"].startswith("180.0° about (+1.00, +0.00, +0.00)")
    assert rows["joint rotation, mean / max"] == "30.0° / 90.0°" and rows["most rotated joints (index in the pose)"].startswith("#2 90°")
    named = dict(pose_summary(pose, ["Root", "Spine", "LeftArm", "Neck"]))  # params.json's joint_names
    assert named["most rotated joints"].startswith("LeftArm 90°")


def test_viewer_is_package_data():
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["fitting"]
    assert "assets/*.js" in data and "assets/viewer/*" in data
    viewer = ROOT / "fitting" / "assets" / "viewer"
    assert "MIT License" in (viewer / "LICENSE").read_text() and "0.187.0" in (viewer / "README.md").read_text()


def chromium() -> str:
    for name in CHROMIUM_NAMES:
        if path := shutil.which(name):
            return path
    pytest.skip(f"chromium not installed: none of {', '.join(CHROMIUM_NAMES)} on PATH (apt-get install -y chromium)")


def screenshot(browser: str, page: Path, png: Path, profile: Path, size=(1200, 1600)) -> np.ndarray:
    """RGB screenshot of ``page`` in headless Chromium, WebGL by SwiftShader."""
    from PIL import Image

    cmd = [browser, "--headless=new", "--no-sandbox", "--no-first-run", "--disable-gpu-sandbox",
           f"--user-data-dir={profile}", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
           "--force-device-scale-factor=1", "--hide-scrollbars", f"--window-size={size[0]},{size[1]}",
           "--virtual-time-budget=15000", f"--screenshot={png}", page.resolve().as_uri()]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0 and png.is_file(), r.stderr[-2000:]
    return np.asarray(Image.open(png).convert("RGB"))


def distinct_colours(rgb: np.ndarray) -> int:
    return len(np.unique(rgb.reshape(-1, 3).astype(np.int32) @ np.array([1, 256, 65536])))


def find_image(shot: np.ndarray, png: Path, size: tuple[int, int], pixelated: bool) -> tuple[float, np.ndarray]:
    """(normalised correlation, the matched region) of ``png`` shown at ``size`` in ``shot``."""
    import cv2

    img = cv2.cvtColor(cv2.imread(str(png)), cv2.COLOR_BGR2RGB)
    img = cv2.resize(img, size, interpolation=cv2.INTER_NEAREST if pixelated else cv2.INTER_AREA
                     if size[0] < img.shape[1] else cv2.INTER_LINEAR)
    grey = lambda a: cv2.cvtColor(a, cv2.COLOR_RGB2GRAY).astype(np.float32)  # noqa: E731
    score = cv2.matchTemplate(grey(np.ascontiguousarray(shot)), grey(img), cv2.TM_CCOEFF_NORMED)
    score = np.nan_to_num(score, nan=-1.0, posinf=-1.0, neginf=-1.0)
    y, x = np.unravel_index(np.argmax(score), score.shape)
    return float(score[y, x]), shot[y:y + size[1], x:x + size[0]]


def test_report_page_renders_in_chromium(tmp_path):
    browser = chromium()
    out = tmp_path / "fit"
    photo = sorted(EXAMPLE.glob("photo.*"))
    cmd = [sys.executable, "-m", "fitting.cli", "fit", "--seg", str(EXAMPLE / "seg.png"),
           "--camera", str(EXAMPLE / "camera.json"), "--keypoints", str(EXAMPLE / "keypoints.json"),
           "--iters", "3", "--resolution", "64", "--out", str(out)]
    cmd += ["--image", str(photo[0])] if photo else []
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    page = check_self_contained(out)
    shot = screenshot(browser, out / REPORT_HTML, tmp_path / "shot.png", tmp_path / "profile")

    # the 3D view: the box of its background colour, holding a shaded scene
    bg = np.abs(shot.astype(np.int32) - np.array(VIEW_BACKGROUND)).max(-1) <= 2
    ys, xs = np.nonzero(bg)
    assert len(ys) > 10_000, "no 3D view box on the page"
    view = shot[ys.min():ys.max() + 1, xs.min():xs.max() + 1]
    assert view.shape[0] > 200 and view.shape[1] > 150, view.shape
    drawn = ~bg[ys.min():ys.max() + 1, xs.min():xs.max() + 1]
    assert drawn.mean() > 0.05, f"3D view blank: {drawn.mean():.1%} of it drawn"
    assert distinct_colours(view) > 500, f"3D view flat: {distinct_colours(view)} colours"
    # the garments are drawn in their colours: bluish (upper) and reddish (lower) pixels
    r_, g_, b_ = (view[..., k].astype(np.int32) for k in range(3))
    assert ((b_ > r_ + 40) & (b_ > g_ + 10)).mean() > 0.01 and ((r_ > b_ + 40) & (r_ > g_ + 20)).mean() > 0.01

    # the pictures: each found where the page shows it, and not blank
    for name in IMAGES:
        tag = page.images[name]
        size = (int(tag["width"]), int(tag["height"]))
        score, region = find_image(shot, out / name, size, "pixelated" in tag.get("class", ""))
        assert score > 0.8, f"{name} not found on the page (best correlation {score:.2f})"
        assert region.std() > 10 and distinct_colours(region) > 10, f"{name} blank"


def test_batch_gallery_links_each_report(tmp_path):
    import cv2

    from fitting.gallery import write_gallery

    out = tmp_path / "batch"
    for name in ("with report", "without"):
        (out / name).mkdir(parents=True)
        cv2.imwrite(str(out / name / "overlay.png"), np.full((60, 40, 3), 100, np.uint8))
    (out / "with report" / REPORT_HTML).write_text("<html></html>")
    write_gallery(out, [{"item": n, "status": "ok", "iou": {"body": 0.5}, "seconds": 1.0}
                        for n in ("with report", "without")])
    page = (out / "index.html").read_text()
    assert 'href="with%20report/report.html"' in page and 'href="without/overlay.png"' in page
    assert "<script" not in page
