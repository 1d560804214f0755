"""clp in the real Mainsail v2.18.0 UI, the way a Klipper user sees it.

One real Klippy + Moonraker stack (tests/stack.py, the real Mainsail client.cfg), the
built Mainsail (shared/mainsail, unpacked here) and Moonraker on one origin behind a
small reverse proxy that does what Mainsail's nginx config does (tests/mainsail_proxy.py),
and one headless Debian Chromium driven by Python playwright (`executable_path`, no
browser download). For all checks of the module:

- the CLP ENABLE / CLP DISABLE buttons of the dashboard's macro panel toggle
  `/server/clp/status` (and the [clp_hold] extra's flag in Klipper);
- during a print the dashboard's webcam panel shows the `clp` webcam and its picture
  changes from layer to layer;
- after the print, History → the job → Details shows clp's auxiliary fields;
- the report link opens the report page;
- a UI on another port than 80 loses the clp picture (Mainsail drops the port from
  relative webcam URLs) and gets it back with the absolute URL the docs give.

`camera: sim` is the only stand-in (no camera here). Screenshots go to $CLP_SCREENS
(default: the test's temporary folder).
"""
from __future__ import annotations

import contextlib
import hashlib
import math
import os
import re
import shutil
import time
from pathlib import Path

import pytest

from mainsail_proxy import MAINSAIL_TGZ, MainsailProxy, serve_on_port_80, unpack_mainsail
from stack import Stack, first_layers

pytestmark = [pytest.mark.stack, pytest.mark.browser]

LAYERS = 5
OPTIONS = {"camera": "sim", "sim_preset": "poor", "sim_seed": 3, "sim_latency": 2.0}
CLP_CAM = "clp"
# the user's own camera, as crowsnest's docs have it in moonraker.conf (listed before any
# camera of the database); the proxy answers /webcam/ with a real photo of a printer
USER_WEBCAM = """
[webcam head]
service: mjpegstreamer-adaptive
stream_url: /webcam/?action=stream
snapshot_url: /webcam/?action=snapshot
target_fps: 2
"""
USER_PHOTO = Path(__file__).resolve().parent.parent.parent / "shared" / "real-photos" / "first-layer" / "setup.jpg"
VIEW = {"width": 1400, "height": 1000}
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--disable-default-apps", "--mute-audio"]


def _missing(msg: str):
    if os.environ.get("CI"):
        pytest.fail(msg)
    pytest.skip(msg)


def _chromium() -> str:
    for p in ("/usr/bin/chromium", shutil.which("chromium") or ""):
        if p and Path(p).exists():
            return p
    _missing("chromium is not installed: `./run test` installs it (Debian package chromium)")


class UserStack(Stack):
    """The stack with the user's own `[webcam head]` in moonraker.conf."""

    def _write_configs(self) -> None:
        super()._write_configs()
        conf = self.data / "config" / "moonraker.conf"
        conf.write_text(conf.read_text() + USER_WEBCAM)


def _camera_still() -> bytes:
    """A real photo of a printer (shared/real-photos), made camera-sized; grey if it is missing."""
    import cv2
    import numpy as np
    img = cv2.imread(str(USER_PHOTO)) if USER_PHOTO.exists() else None
    if img is None:
        img = np.full((480, 640, 3), 90, np.uint8)
    img = cv2.resize(img, (640, int(640 * img.shape[0] / img.shape[1])), interpolation=cv2.INTER_AREA)
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()


class UI:
    """The stack, the proxy and one browser page on the proxy's origin."""

    def __init__(self, st: Stack, proxy: MainsailProxy, page, screens: Path, src: Path):
        self.st, self.proxy, self.page, self.screens, self.src = st, proxy, page, screens, src
        self.page_errors: list[str] = []
        page.on("pageerror", lambda e: self.page_errors.append(str(e)))

    def goto(self, route: str = "/") -> None:
        self.page.goto(self.proxy.url + route, wait_until="domcontentloaded")
        # connected and Klippy ready: the status panel's toolhead controls and the macro panel are drawn
        self.page.locator(".macros-panel").first.wait_for(state="visible", timeout=30_000) if route == "/" else None

    def shot(self, name: str, locator=None) -> Path:
        out = self.screens / f"mainsail-{name}.png"
        if locator is None:
            self.page.evaluate("() => window.scrollTo(0, 0)")    # the page as it opens, not where a panel was
        (locator or self.page).screenshot(path=str(out))
        return out

    def macro_button(self, label: str):
        return self.page.locator(".macros-panel button.v-btn", has_text=re.compile(rf"^\s*{label}\s*$"))


@pytest.fixture(scope="module")
def ui(tmp_path_factory, bundled_bellow):
    try:
        from playwright import sync_api
    except ImportError:
        _missing("playwright is not installed: it is in the test extra (`./run setup` installs it)")
    exe = _chromium()
    if not MAINSAIL_TGZ.exists():
        _missing(f"the built Mainsail is not at {MAINSAIL_TGZ} (shared/ beside the repository)")
    tmp = tmp_path_factory.mktemp("mainsail-ui")
    screens = Path(os.environ.get("CLP_SCREENS") or tmp / "screens")
    screens.mkdir(parents=True, exist_ok=True)
    src = first_layers(bundled_bellow(0.3), tmp / "bellow_ui.gcode", LAYERS)
    dist = unpack_mainsail(tmp / "mainsail")
    with UserStack(tmp, clp_options=OPTIONS) as st, contextlib.ExitStack() as stack, \
            sync_api.sync_playwright() as pw:
        try:
            # on port 80, as nginx serves Mainsail (the port matters: mainsail_proxy.py)
            proxy = stack.enter_context(serve_on_port_80(dist, st.url, _camera_still()))
        except PermissionError:
            proxy = stack.enter_context(MainsailProxy(dist, st.url, _camera_still()))
        st.upload(src)
        browser = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        try:
            page = browser.new_context(viewport=VIEW).new_page()
            yield UI(st, proxy, page, screens, src)
        finally:
            browser.close()


def _js_round3(v: float) -> str:
    """JavaScript's `String(Math.round(v * 1e3) / 1e3)` (how Mainsail prints a field's value)."""
    r = math.floor(v * 1000 + 0.5) / 1000
    return str(int(r)) if r == int(r) else repr(r)


def _status(st: Stack) -> dict:
    return st.get("/server/clp/status")


def test_macro_buttons_toggle_inspection(ui):
    st, page = ui.st, ui.page
    ui.goto("/")
    assert _status(st)["enabled"] is True
    disable, enable = ui.macro_button("CLP DISABLE"), ui.macro_button("CLP ENABLE")
    disable.wait_for(state="visible", timeout=30_000)
    assert enable.count() == 1
    # the macros' internals are not offered as buttons (underscore macros are hidden by Mainsail)
    labels = [t.strip() for t in page.locator(".macros-panel button.v-btn").all_inner_texts()]
    assert " CLP STATE" not in labels and "CLP STATE" not in labels, labels

    console = page.locator(".miniconsole-panel").first    # the dashboard's console panel
    disable.click()
    st.wait_until(lambda: _status(st)["enabled"] is False, timeout=15, what="CLP DISABLE to reach the component")
    assert st.hold()["enabled"] is False
    page.get_by_text("layer inspection disabled (from the next layer)").first.wait_for(timeout=15_000)
    ui.shot("macros", page.locator(".macros-panel").first)
    ui.shot("console-disabled", console)

    enable.click()
    st.wait_until(lambda: _status(st)["enabled"] is True, timeout=15, what="CLP ENABLE to reach the component")
    assert st.hold()["enabled"] is True
    # what the macros answered is in Mainsail's console, as the user reads it
    page.get_by_text("layer inspection enabled (from the next layer)").first.wait_for(timeout=15_000)
    ui.shot("console-enabled", console)
    ui.shot("dashboard-idle")
    assert ui.page_errors == [], ui.page_errors


# ---- one print, watched from the dashboard ------------------------------------
_FRAME_JS = """() => {
  const img = document.querySelector('.webcam-panel img.webcamImage[alt="clp"]');
  if (!img || !img.complete || !img.naturalWidth || img.style.display === 'none') return null;
  const c = document.createElement('canvas'); c.width = 64; c.height = 48;
  const g = c.getContext('2d'); g.drawImage(img, 0, 0, 64, 48);
  return {src: img.currentSrc, w: img.naturalWidth, h: img.naturalHeight,
          px: Array.from(g.getImageData(0, 0, 64, 48).data.filter((_, i) => i % 4 === 1))};
}"""


def _pick_camera(page, name: str) -> list[str]:
    """Open the webcam panel's camera menu, pick `name` (or "all"); returns the menu's entries."""
    panel = page.locator(".webcam-panel").first
    current = "All" if name != "all" else CLP_CAM
    panel.locator("button", has_text=re.compile(rf"^\s*{current}\s*$", re.I)).first.click()
    menu = page.locator(".menuable__content__active .v-list-item")
    menu.first.wait_for(timeout=10_000)
    entries = [t.strip().lower() for t in menu.all_inner_texts()]
    menu.filter(has_text=re.compile(rf"^\s*{name}\s*$", re.I)).first.click()
    head = "!" if name != "all" else ""
    page.wait_for_function(f"() => {head}document.querySelector('.webcam-panel img.webcamImage[alt=\"head\"]')",
                           timeout=10_000)
    return entries


@pytest.fixture(scope="module")
def printed(ui):
    """Print the file once with the dashboard open; sample the webcam panel's picture
    (its decoded pixels, through a canvas: same origin, so readable) all along."""
    st, page = ui.st, ui.page
    st.post("/server/clp/enable", enabled=True)
    ui.goto("/")
    idle = None
    cam_menu: list[str] = []
    panel = page.locator(".webcam-panel").first
    try:       # the panel's picture before the print: clp's placeholder
        page.wait_for_function(f"({_FRAME_JS})() !== null", timeout=20_000)
        f = page.evaluate(_FRAME_JS)
        idle = hashlib.sha1(bytes(f["px"])).hexdigest()
        ui.shot("webcam-panel-idle", panel)
        # the panel's camera menu (All, then each camera): the user picks clp alone
        cam_menu = _pick_camera(page, CLP_CAM)
    except Exception as e:  # noqa: BLE001 - no clp picture: the webcam test says so
        cam_menu = [f"(no clp picture before the print: {e!r:.300})"]
    st.post("/printer/print/start", filename=ui.src.name)
    samples: list[dict] = []          # {t, layer (last finished), hash, src}
    shot = False
    shot_at = LAYERS // 2 + 1
    end = time.monotonic() + 240
    state = "printing"
    while time.monotonic() < end:
        state = st.query("print_stats")["print_stats"]["state"]
        last = (_status(st).get("last_layer") or {}).get("layer")
        f = page.evaluate(_FRAME_JS)
        wf = st.data / "clp" / "webcam" / f"{CLP_CAM}.jpg"
        file_hash = hashlib.sha1(wf.read_bytes()).hexdigest() if wf.exists() else None
        if f:
            samples.append({"t": time.monotonic(), "layer": last, "file": file_hash, "src": f["src"], "size": (f["w"], f["h"]),
                            "hash": hashlib.sha1(bytes(f["px"])).hexdigest()})
        if last == shot_at and not shot:       # quick: a layer's picture is up for a few seconds
            shot = True
            ui.shot("dashboard-printing")
            if f:
                ui.shot("webcam-panel-printing", panel)
        if state in ("complete", "error", "cancelled"):
            break
        time.sleep(0.3)
    st.wait_until(lambda: (_status(st)["print"] or {}).get("active") is False, timeout=30, what="the report to be written")
    time.sleep(2.0)                   # the last layer's picture, as the panel shows it after the print
    f = page.evaluate(_FRAME_JS)
    if f:
        samples.append({"t": time.monotonic(), "layer": "after", "src": f["src"], "size": (f["w"], f["h"]),
                        "hash": hashlib.sha1(bytes(f["px"])).hexdigest()})
    if cam_menu and cam_menu[0] == "all":
        _pick_camera(page, "all")     # Mainsail keeps the choice in Moonraker's database: as it was
    return {"state": state, "samples": samples, "status": _status(st), "idle": idle, "cam_menu": cam_menu}


def test_print_completes(printed):
    assert printed["state"] == "complete"
    assert printed["status"]["print"]["layers"] == LAYERS


def test_job_details_dialog_shows_clp_fields(ui, printed):
    st, page = ui.st, ui.page
    job = st.get("/server/history/list", limit=1)["jobs"][0]
    assert job["filename"] == ui.src.name and job["status"] == "completed"
    aux = [a for a in job["auxiliary_data"] if a["provider"] == "clp_klipper"]
    assert len(aux) == 6, job["auxiliary_data"]
    ui.goto("/history")
    row = page.locator("tr", has_text=ui.src.name).first
    row.wait_for(timeout=30_000)
    row.click(button="right")
    page.locator(".v-menu__content .v-list-item", has_text="Details").first.click()
    dialog = page.locator(".history-detail-dialog").first
    dialog.wait_for(timeout=15_000)
    text = dialog.inner_text()
    for a in aux:
        # Mainsail's own formatting: round(value * 1000) / 1000, a space, the unit
        shown = f"{_js_round3(a['value'])} {a['units']}"
        assert a["description"] in text, (a, text)
        assert shown in text, (a, shown, text)
    # the clp rows are at the end of the dialog's list: scroll them into view for the picture
    dialog.get_by_text(aux[-1]["description"]).first.scroll_into_view_if_needed()
    ui.shot("job-details", dialog)
    inspected = next(a for a in aux if a["name"] == "layers_inspected")
    assert inspected["value"] == LAYERS
    page.keyboard.press("Escape")


def test_webcam_panel_shows_the_inspected_layer(ui, printed):
    st = ui.st
    cams = st.get("/server/webcams/list")["webcams"]
    names = [c["name"] for c in cams]
    if CLP_CAM not in names:
        pytest.xfail("no clp webcam in Moonraker's webcam list (issue #15 item 1 not on this branch)")
    assert names[0] == "head", names                   # never the first camera: the user's comes first
    # the panel's camera menu, as the user picks a camera: All, the user's, then clp
    assert printed["cam_menu"] == ["all", "head", CLP_CAM], printed["cam_menu"]
    clp = next(c for c in cams if c["name"] == CLP_CAM)
    assert clp["service"] == "mjpegstreamer-adaptive" and clp["snapshot_url"].startswith("/"), clp
    if ui.proxy.port != 80:
        pytest.skip("port 80 cannot be bound here (not root): Mainsail drops the page's port from "
                    "relative webcam URLs outside /webcam (mainsail_proxy.py)")
    samples = printed["samples"]
    assert samples, "the dashboard's webcam panel never showed the clp picture"
    # the relative snapshot URL resolved against the page's origin (the proxy), as on a user's host
    assert all(s["src"].startswith(ui.proxy.url + clp["snapshot_url"].split("?")[0]) for s in samples), samples[0]
    polled = [r for r in ui.proxy.requests if r[1].startswith(clp["snapshot_url"].split("?")[0])]
    assert polled and all(r[2] == 200 for r in polled)
    # a new picture for each layer: in the order the panel showed them, a picture per layer
    # besides the placeholder, none shown again after another (no going back). The last
    # layer's picture is up only until the print ends (then the placeholder), a second or
    # two here, where moves take no time: it may be missed by a 1 fps panel and this sampling.
    assert printed["idle"] is not None
    during = [s for s in samples if s["layer"] != "after"]
    seq = [s["hash"] for i, s in enumerate(during) if i == 0 or s["hash"] != during[i - 1]["hash"]]
    layered = [h for h in seq if h != printed["idle"]]
    files = {s["file"] for s in during if s["file"]}       # what clp wrote, as sampled
    assert len(files) >= LAYERS - 1, f"clp wrote {len(files)} pictures for {LAYERS} layers"
    assert len(set(layered)) >= max(LAYERS - 1, len(files) - 1), f"{len(set(layered))} pictures for {LAYERS} layers: {seq}"
    assert len(layered) == len(set(layered)), f"a picture came back: {seq}"
    after = [s["hash"] for s in samples if s["layer"] == "after"]
    assert after and after[0] in (layered[-1], printed["idle"])


_REPORT = "/server/clp/report"          # the console's link: /server/clp/report/<view>/report.html
_REPORT_PAGE = "/server/clp/report.html"   # ?job_id= (status report_url), behind Moonraker's authorisation


def _check_report_page(ui, report, name: str) -> None:
    report.wait_for_load_state("load", timeout=30_000)
    report.wait_for_url(re.compile(re.escape(ui.proxy.url + _REPORT) + r"/[^/]+/report\.html"), timeout=30_000)
    text = report.inner_text("body")
    assert ui.src.name in text, text[:500]
    # every image of the page (thumbnails and frames, under the same view's URLs) decodes
    broken = report.evaluate("""() => Promise.all([...document.images].map(i => { i.loading = 'eager';
        return i.decode().then(() => null, () => i.src); })).then(r => r.filter(x => x))""")
    assert broken == [], broken
    report.screenshot(path=str(ui.screens / f"mainsail-{name}.png"))


def test_report_link_opens_the_page(ui, printed):
    """The console's end-of-print line is a link (Mainsail shows console lines as HTML):
    clicking it opens the report in a new tab, on the UI's origin."""
    st, page = ui.st, ui.page
    ui.goto("/console")
    link = page.locator(f'a[href*="{_REPORT}/"]')
    try:
        link.first.wait_for(timeout=15_000)
    except Exception:  # noqa: BLE001 - said below
        status = _status(st)
        if not (status.get("print") or {}).get("report_url"):
            pytest.xfail("no report link on the console nor report_url in /server/clp/status "
                         "(issue #15 item 3 not on this branch)")
        raise AssertionError("Mainsail's console shows no link to the report")
    assert link.first.get_attribute("target") == "_blank"
    ui.shot("console-report-link")
    with page.context.expect_page() as new:
        link.first.click()
    report = new.value
    try:
        _check_report_page(ui, report, "report")
        report.set_viewport_size({"width": 390, "height": 844})     # a phone
        report.screenshot(path=str(ui.screens / "mainsail-report-phone.png"))
        wide = report.evaluate("() => document.documentElement.scrollWidth")
        assert wide <= 400, f"the report is {wide}px wide on a 390px-wide phone screen"
    finally:
        report.close()


def test_status_report_url_opens_with_a_oneshot_token(ui, printed):
    """`report_url` of /server/clp/status, opened in a new tab with a one-shot token
    (what a client with a login does), through the same origin."""
    url = (_status(ui.st).get("print") or {}).get("report_url")
    if not url:
        pytest.xfail("no report_url in /server/clp/status (issue #15 item 3 not on this branch)")
    assert url.startswith(_REPORT_PAGE + "?job_id="), url
    page = ui.page
    token = page.evaluate("() => fetch('/access/oneshot_token').then(r => r.json()).then(j => j.result)")
    report = page.context.new_page()
    try:
        report.goto(f"{ui.proxy.url}{url}&token={token}")
        _check_report_page(ui, report, "report-from-status")
    finally:
        report.close()


def test_known_limit_ui_on_another_port_loses_the_clp_picture(ui, printed):
    """Mainsail 2.18 resolves a relative webcam URL against `http://<hostname>/` (no port),
    putting the page's port back only for URLs under /webcam: with the UI on port 81 (as
    KIAUH puts a second UI) the clp picture is asked of port 80, and the panel shows an
    error. The user's way out (docs/klipper.md): an absolute snapshot URL in Mainsail's
    webcam settings, which clp keeps (checked too). This test says when that stops being so."""
    if ui.proxy.port != 80:
        pytest.skip("the proxy of this module is not on port 80")
    import random
    host = f"127.{random.randint(1, 254)}.{random.randint(1, 254)}.{random.randint(1, 254)}"
    with MainsailProxy(ui.proxy.dist, ui.st.url, ui.proxy.camera_still, host=host) as other:
        page = ui.page.context.new_page()
        try:
            page.goto(other.url + "/", wait_until="domcontentloaded")
            img = page.locator('.webcam-panel img.webcamImage[alt="clp"]')
            img.wait_for(state="attached", timeout=30_000)
            page.wait_for_function("() => { const i = document.querySelector("
                                   "'.webcam-panel img.webcamImage[alt=\"clp\"]'); return i && i.src.includes('/server/'); }",
                                   timeout=30_000)
            src = img.get_attribute("src")
            assert src.startswith(f"http://{host}/server/clp/webcam/snapshot"), src     # the port is gone
            page.get_by_text("Error while connecting").first.wait_for(timeout=15_000)
            # the user's own camera, under /webcam, keeps the page's port and shows
            head = page.locator('.webcam-panel img.webcamImage[alt="head"]')
            assert head.get_attribute("src").startswith(other.url + "/webcam/"), head.get_attribute("src")
            page.locator(".webcam-panel").first.screenshot(path=str(ui.screens / "mainsail-webcam-panel-other-port.png"))
            # the way out (docs/klipper.md): the user sets an absolute snapshot URL on the clp
            # entry (Mainsail's webcam settings save it through POST /server/webcams/item); the
            # picture shows, and clp keeps the user's edit
            cam = next(c for c in ui.st.get("/server/webcams/list")["webcams"] if c["name"] == CLP_CAM)
            absolute = f"{other.url}/server/clp/webcam/snapshot"
            ui.st.request("POST", "/server/webcams/item", body={"uid": cam["uid"], "name": CLP_CAM,
                                                                 "snapshot_url": absolute, "stream_url": absolute})
            page.wait_for_function("() => { const i = document.querySelector("
                                   "'.webcam-panel img.webcamImage[alt=\"clp\"]'); "
                                   "return i && i.complete && i.naturalWidth > 0 && i.style.display !== 'none'; }",
                                   timeout=30_000)
            assert img.get_attribute("src").startswith(absolute), img.get_attribute("src")
            page.locator(".webcam-panel").first.screenshot(path=str(ui.screens / "mainsail-webcam-panel-other-port-fixed.png"))
            time.sleep(1.0)
            kept = next(c for c in ui.st.get("/server/webcams/list")["webcams"] if c["uid"] == cam["uid"])
            assert kept["snapshot_url"] == absolute, kept
        finally:
            page.close()
