"""report.html in a real headless Chromium (Debian's /usr/bin/chromium).

The DevTools protocol over --remote-debugging-pipe (no port, no network)
collects console messages, uncaught exceptions and failed loads; the page is
screenshotted and the PNG inspected with OpenCV: not blank, the plot's bar
colours inside the plot's own box, the heatmap's outline drawn. A plain
`chromium --screenshot` run is checked too (what a user's CI would do).
"""
from __future__ import annotations

import base64
import fcntl
import json
import os
import select
import shutil
import subprocess
import tempfile
import time

import cv2
import numpy as np
import pytest

from clp_klipper.commands.replay import replay
from clp_klipper.report import AFTER, BEFORE, REPLAY, write_replay_html, write_report_html

from report_fixture import make_report, with_vision_extras

pytestmark = pytest.mark.browser

FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-default-apps", "--disable-extensions", "--mute-audio", "--hide-scrollbars"]
W, H = 1280, 2000


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(name)
        if p:
            return p
    msg = "chromium is not installed: `./run test` installs it (Debian package chromium)"
    if os.environ.get("CI"):
        pytest.fail(msg)
    pytest.skip(msg)


class Cdp:
    """A minimal DevTools client over the pipe: fd 3 carries commands in, fd 4 events out
    (each message is JSON terminated by NUL)."""

    def __init__(self, exe: str, profile: str):
        self.to_r, self.to_w = os.pipe()
        self.from_r, self.from_w = os.pipe()
        to_r, from_w = self.to_r, self.from_w

        def fds():
            # Move both ends above 10 first, so that placing them at 3 and 4 clobbers neither.
            a, b = fcntl.fcntl(to_r, fcntl.F_DUPFD, 10), fcntl.fcntl(from_w, fcntl.F_DUPFD, 10)
            os.dup2(a, 3)
            os.dup2(b, 4)

        self.proc = subprocess.Popen([exe, *FLAGS, "--remote-debugging-pipe", f"--user-data-dir={profile}",
                                      f"--window-size={W},{H}", "about:blank"],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                     close_fds=False, preexec_fn=fds)
        os.close(to_r)
        os.close(from_w)
        self.buf = b""
        self.next_id = 0
        self.events: list[dict] = []

    def send(self, method: str, params: dict | None = None, session: str | None = None, timeout: float = 30.0) -> dict:
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self.to_w, json.dumps(msg).encode() + b"\0")
        want = self.next_id
        deadline = time.monotonic() + timeout
        while True:
            m = self._read(deadline)
            if m.get("id") == want:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m.get("result", {})
            self.events.append(m)

    def wait_event(self, method: str, timeout: float = 30.0) -> dict:
        for e in self.events:
            if e.get("method") == method:
                return e
        deadline = time.monotonic() + timeout
        while True:
            m = self._read(deadline)
            self.events.append(m)
            if m.get("method") == method:
                return m

    def _read(self, deadline: float) -> dict:
        while b"\0" not in self.buf:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("chromium did not answer in time")
            r, _, _ = select.select([self.from_r], [], [], left)
            if r:
                chunk = os.read(self.from_r, 1 << 20)
                if not chunk:
                    raise RuntimeError("chromium closed the DevTools pipe")
                self.buf += chunk
        raw, self.buf = self.buf.split(b"\0", 1)
        return json.loads(raw)

    def close(self) -> None:
        try:
            os.write(self.to_w, json.dumps({"id": 0, "method": "Browser.close"}).encode() + b"\0")
            self.proc.wait(timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            self.proc.kill()
            self.proc.wait(timeout=10)
        for fd in (self.to_w, self.from_r):
            try:
                os.close(fd)
            except OSError:
                pass


def load_in_chromium(url: str, width: int = W, height: int = H, mobile: bool = False, full_page: bool = False,
                     extra_js: str | None = None) -> tuple[np.ndarray, list[str], dict]:
    """Load `url`; returns (screenshot BGR, problems reported by the page, element boxes).

    `mobile`: a phone's viewport (the page's viewport meta applies); `full_page`: the
    screenshot covers the whole page's height; `extra_js`: an expression whose JSON value is
    returned in boxes["extra"]."""
    exe = _chromium()
    with tempfile.TemporaryDirectory(prefix="clp-chromium-") as profile:
        cdp = Cdp(exe, profile)
        try:
            target = cdp.send("Target.createTarget", {"url": "about:blank"})["targetId"]
            sid = cdp.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
            for m in ("Page.enable", "Runtime.enable", "Log.enable", "Network.enable"):
                cdp.send(m, session=sid)
            cdp.send("Emulation.setDeviceMetricsOverride",
                     {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": mobile}, session=sid)
            cdp.send("Page.navigate", {"url": url}, session=sid)
            cdp.wait_event("Page.loadEventFired")
            boxes = json.loads(cdp.send("Runtime.evaluate", {"returnByValue": True, "expression": """JSON.stringify(
                Object.fromEntries(['defects-plot','heatmap','time-bar','h-summary'].map(id => {
                  const e = document.getElementById(id); if (!e) return [id, null];
                  const r = e.getBoundingClientRect(); return [id, [r.left, r.top, r.width, r.height]]; })))"""},
                                         session=sid)["result"]["value"])
            # Every image, lazy ones and those in closed <details> too, must decode.
            images = cdp.send("Runtime.evaluate", {"returnByValue": True, "awaitPromise": True, "expression":
                              "Promise.all([...document.images].map(i => { i.loading = 'eager'; "
                              "return i.decode().then(() => null, () => i.src); })).then(r => r.filter(x => x))"},
                              session=sid)["result"]["value"]
            if extra_js:
                boxes["extra"] = json.loads(cdp.send("Runtime.evaluate", {"returnByValue": True, "expression":
                                                      f"JSON.stringify({extra_js})"}, session=sid)["result"]["value"])
            shot_args: dict = {"format": "png"}
            if full_page:
                dims = cdp.send("Page.getLayoutMetrics", session=sid)["cssContentSize"]
                shot_args.update(captureBeyondViewport=True, clip={"x": 0, "y": 0, "width": width,
                                                                   "height": min(16000, dims["height"]), "scale": 1})
            shot = cdp.send("Page.captureScreenshot", shot_args, session=sid)["data"]
        finally:
            cdp.close()
    problems = [f"image did not load: {s}" for s in images]
    for e in cdp.events:
        m, p = e.get("method"), e.get("params", {})
        if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert", "warning"):
            problems.append("console: " + " ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", [])))
        elif m == "Runtime.exceptionThrown":
            problems.append("uncaught: " + p.get("exceptionDetails", {}).get("text", ""))
        elif m == "Log.entryAdded" and p.get("entry", {}).get("level") in ("error", "warning"):
            problems.append("log: " + p["entry"].get("text", ""))
        elif m == "Network.loadingFailed":
            problems.append("load failed: " + p.get("errorText", ""))
        elif m == "Network.requestWillBeSent" and not p.get("request", {}).get("url", "").startswith(("file:", "data:", "about:")):
            problems.append("network request: " + p["request"]["url"])
    img = cv2.imdecode(np.frombuffer(base64.b64decode(shot), np.uint8), cv2.IMREAD_COLOR)
    return img, problems, boxes


def _colour_mask(img: np.ndarray, hex_colour: str, tol: int = 12) -> np.ndarray:
    rgb = np.array([int(hex_colour[i:i + 2], 16) for i in (1, 3, 5)])
    bgr = rgb[::-1]
    return np.all(np.abs(img.astype(int) - bgr) <= tol, axis=2)


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    d = make_report(tmp_path_factory.mktemp("browser") / "print", n_layers=16, seed=5)
    return write_report_html(d)


def test_harness_sees_console_errors(tmp_path):
    """The check below can fail: a page with a script error and a missing image is caught."""
    bad = tmp_path / "bad.html"
    bad.write_text('<!DOCTYPE html><html><body><img src="nope.jpg"><script>console.error("boom"); '
                   'undefinedFunction();</script></body></html>')
    _, problems, _ = load_in_chromium(bad.as_uri())
    text = "\n".join(problems)
    assert "boom" in text and "uncaught" in text and "nope.jpg" in text


def test_report_loads_clean_and_shows_the_plots(page):
    img, problems, boxes = load_in_chromium(page.as_uri())
    assert problems == [], problems
    assert img is not None and img.shape[:2] == (H, W)
    # Not blank: the page has text and charts, not one flat colour.
    grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    assert grey.std() > 20 and (grey < 100).mean() > 0.005
    # The defects plot: its box is on screen, and the bar colours are inside it.
    x, y, w, h = (int(round(v)) for v in boxes["defects-plot"])
    assert w > 600 and h > 150 and y + h < H
    plot = img[y:y + h, x:x + w]
    before, after = _colour_mask(plot, BEFORE), _colour_mask(plot, AFTER)
    assert before.sum() > 300, "no 'before' bars drawn in the plot"
    assert after.sum() > 50, "no 'after' bars drawn in the plot"
    # The bars stand on the axis: the orange pixels are in the lower part of the box, spread over its width.
    ys, xs = np.nonzero(before)
    assert ys.max() > 0.6 * h and xs.max() - xs.min() > 0.3 * w
    # Outside the plot box the orange appears only in the legend and the heatmap's key, not bars.
    assert _colour_mask(img[:y], BEFORE).sum() < before.sum()
    # The heatmap: dark outline strokes and shaded cells inside its box.
    hx, hy, hw, hh = (int(round(v)) for v in boxes["heatmap"])
    heat = img[hy:hy + hh, hx:hx + hw]
    assert hw > 300 and hh > 200
    assert (cv2.cvtColor(heat, cv2.COLOR_BGR2GRAY) < 60).sum() > 400
    assert _colour_mask(heat, "#fdd0a2", 10).sum() + _colour_mask(heat, "#a63603", 10).sum() > 100


def test_plain_screenshot_cli(page, tmp_path):
    """What a user's script would run: chromium --screenshot, then look at the PNG."""
    exe = _chromium()
    shot = tmp_path / "shot.png"
    profile = tmp_path / "profile"
    profile.mkdir()
    res = subprocess.run([exe, *FLAGS, f"--user-data-dir={profile}", f"--screenshot={shot}",
                          f"--window-size={W},{H}", "--enable-logging=stderr", "--v=0", page.as_uri()],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr[-2000:]
    console = [ln for ln in res.stderr.splitlines() if "CONSOLE" in ln or "Uncaught" in ln]
    assert console == []
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[1] == W
    assert _colour_mask(img, BEFORE).sum() > 300 and _colour_mask(img, AFTER).sum() > 50


def test_replay_page_loads_clean(page):
    res = replay(page.parent, threshold=2)
    assert res["summary"]["newly_corrected"] > 0
    img, problems, boxes = load_in_chromium(write_replay_html(page.parent, res).as_uri())
    assert problems == [], problems
    x, y, w, h = (int(round(v)) for v in boxes["defects-plot"])
    plot = img[y:y + h, x:x + w]
    assert _colour_mask(plot, BEFORE).sum() > 300 and _colour_mask(plot, REPLAY).sum() > 50


PHONE_W = 380
# Whatever sticks out past the viewport's right edge (visible elements only), and the page's width.
OVERFLOW_JS = ("{sw: document.documentElement.scrollWidth, iw: window.innerWidth, "
               "wide: [...document.querySelectorAll('body *')].filter(e => { const r = e.getBoundingClientRect(); "
               "return r.width > 0 && r.right > window.innerWidth + 1; }).slice(0, 8).map(e => e.tagName + '.' + e.className), "
               "thead: getComputedStyle(document.querySelector('table.layers thead')).display, "
               "card: (() => { const r = document.querySelector('tr.flagged').getBoundingClientRect(); "
               "return [r.left, r.top + window.scrollY, r.width, r.height]; })(), "
               "plot: (() => { const r = document.getElementById('defects-plot').getBoundingClientRect(); "
               "return [r.left, r.top + window.scrollY, r.width, r.height]; })()}")


def test_report_on_a_phone(tmp_path):
    """A 380 px wide phone: the page reflows (no sideways scroll), each layer row is a card,
    the charts scale down; the PNG is kept beside the page (phone.png) to look at."""
    d = make_report(tmp_path / "print", n_layers=16, seed=5)
    rep = with_vision_extras(json.loads((d / "report.json").read_text()), gaps_on=(2, 6), learned_from=(1, 3, 4))
    (d / "report.json").write_text(json.dumps(rep))
    img, problems, boxes = load_in_chromium(write_report_html(d).as_uri(), width=PHONE_W, height=800, mobile=True,
                                            full_page=True, extra_js=OVERFLOW_JS)
    cv2.imwrite(str(d / "phone.png"), img)
    assert problems == [], problems
    ex = boxes["extra"]
    assert ex["iw"] == PHONE_W and ex["sw"] <= PHONE_W, ex        # no horizontal scroll of the page
    assert ex["wide"] == [], ex["wide"]
    assert ex["thead"] == "none"                                    # rows are cards with their own labels
    assert img.shape[1] == PHONE_W and img.shape[0] > 2000
    # Nothing is cut at the right edge: the last columns of the screenshot are page background.
    edge = cv2.cvtColor(img[:, -6:], cv2.COLOR_BGR2GRAY)
    assert (edge > 240).mean() > 0.995
    # A flagged layer's card: as wide as the screen less the margins, its border drawn.
    x, y, w, h = (int(round(v)) for v in ex["card"])
    assert 300 <= w <= PHONE_W and h > 150
    card = img[y + 8:y + h - 8, x:x + w]
    assert _colour_mask(card[:, :3], "#1864ab", 30).mean() > 0.8          # a flagged card's blue left edge
    assert (cv2.cvtColor(card[:, -3:], cv2.COLOR_BGR2GRAY).min(axis=1) < 240).mean() > 0.8   # its right border, on screen
    # The defects plot scaled to the screen, its bars drawn inside it.
    x, y, w, h = (int(round(v)) for v in ex["plot"])
    assert w <= PHONE_W and h > 100
    assert _colour_mask(img[y:y + h, x:x + w], BEFORE).sum() > 40
