"""A print's report page through Moonraker, behind its authorisation.

GET /server/clp/report.html[?job_id=ID] (authorised as every Moonraker endpoint: an API key,
a login's token, a trusted client, or a one-shot token from /access/oneshot_token in
`?token=`, as a link opened in a new tab needs) answers a small page that forwards to
/server/clp/report/<view>/report.html. <view> is a random key for that one report, made for
the authorised request and valid for VIEW_HOURS (in memory: a Moonraker restart ends it):
the page's thumbnails, frames and replay page are relative links, and the browser loads
them from the same folder of URLs without a token (an `<img>` sends none). Only files
inside the report's folder are served. A job with no report answers 404 with what to do.

The console line at the end of a print carries such a link (Mainsail shows console lines
as HTML, so it is a link there); /server/clp/status has `report_url` (the job's
report.html URL, to open with a one-shot token). Nothing here holds a print: it runs after
the print's report is written.
"""
from __future__ import annotations

import html
import os
import secrets
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from .component import ClpKlipper

VIEW_HOURS = 24.0
PAGE = "/server/clp/report.html"
FILES = "/server/clp/report"
TYPES = {"html": "text/html; charset=utf-8", "jpg": "image/jpeg", "jpeg": "image/jpeg", "png": "image/png",
         "svg": "image/svg+xml", "json": "application/json", "css": "text/css", "yaml": "text/plain; charset=utf-8"}


def report_url(job_id: str | None) -> str | None:
    """The report page's URL (relative to Moonraker's root); open it with a one-shot token."""
    return f"{PAGE}?job_id={job_id}" if job_id else None


class ReportWeb:
    def __init__(self, comp: "ClpKlipper") -> None:
        self.comp = comp
        self.server = comp.server
        self.views: dict[str, tuple[str, float, str | None]] = {}   # key -> (report folder, expiry, job id)
        from moonraker.common import RequestType, TransportType  # only inside Moonraker
        self.server.register_endpoint(PAGE, RequestType.GET, self._ep_page, transports=TransportType.HTTP,
                                      wrap_result=False, content_type=TYPES["html"])
        for ext, ctype in TYPES.items():
            # one endpoint per type (an endpoint has one Content-Type); the key in the path authorises
            self.server.register_endpoint(rf"{FILES}/(?P<view>[A-Za-z0-9_-]{{16,64}})/(?P<file>[^?]+\.{ext})",
                                          RequestType.GET, self._ep_file, transports=TransportType.HTTP,
                                          wrap_result=False, content_type=ctype, auth_required=False)

    def view_link(self, report_dir: str, job_id: str | None) -> str:
        """A URL of the report page that opens without a token for VIEW_HOURS."""
        now = time.time()
        self.views = {k: v for k, v in self.views.items() if v[1] > now}
        for k, (d, exp, _j) in self.views.items():
            if d == report_dir and exp - now > VIEW_HOURS * 3600 / 2:
                return f"{FILES}/{k}/report.html"
        key = secrets.token_urlsafe(18)
        self.views[key] = (report_dir, now + VIEW_HOURS * 3600, job_id)
        return f"{FILES}/{key}/report.html"

    def _no_report(self, job_id: str | None) -> Exception:
        keep = self.comp.opts.report_retention
        what = f"job {job_id}" if job_id else "any print yet"
        return self.server.error(
            f"no clp report for {what}: clp writes one for each print it inspected and keeps the last {keep} "
            "(report_retention in [clp_klipper]); GET /server/clp/status has the report_url of the current or last "
            "print, and Moonraker's job history the job ids", 404)

    async def _ep_page(self, web_request) -> str:
        job_id = web_request.get_str("job_id", None)
        d = self.comp.report_folder(job_id)
        if d and os.path.isdir(d) and not os.path.isfile(os.path.join(d, "report.html")):
            raise self.server.error("the report page of this print is written when the print ends: GET "
                                    "/server/clp/report has its figures so far", 404)
        if not d or not os.path.isfile(os.path.join(d, "report.html")):
            raise self._no_report(job_id)
        link = self.view_link(d, job_id)
        # relative: behind a proxy that puts Moonraker under a path, the browser stays under it
        rel = html.escape(link[len("/server/clp/"):], quote=True)
        return ("<!doctype html><html><head><meta charset='utf-8'>"
                f"<meta http-equiv='refresh' content='0; url={rel}'><title>clp report</title></head>"
                f"<body><p><a href='{rel}'>Open the clp report</a></p></body></html>")

    async def _ep_file(self, web_request) -> bytes:
        key = web_request.get_str("view")
        name = web_request.get_str("file")
        view = self.views.get(key)
        if view is None or view[1] < time.time():
            self.views.pop(key, None)
            raise self.server.error("this clp report link has expired (or Moonraker restarted): open the report "
                                    f"again from the console's last link or {PAGE}?job_id=...", 404)
        root = os.path.realpath(view[0])
        path = os.path.realpath(os.path.join(root, name))
        if os.path.commonpath([root, path]) != root or not os.path.isfile(path):
            raise self.server.error(f"{name}: not in this report", 404)
        return await self.comp.eventloop.run_in_thread(_read, path)

    async def announce(self, sess) -> None:
        """The console line at the end of a print: a link to its report."""
        d = sess.report_dir
        if not os.path.isfile(os.path.join(d, "report.html")):
            return
        link = self.view_link(d, sess.job_id)
        name = os.path.basename(sess.filename)
        rel = link[1:]   # from the UI's root, like the webcam's URLs
        await self.comp.console(f"clp: the report of {name}: <a href='/{rel}' target='_blank'>open it</a> "
                                 f"(valid {VIEW_HOURS:.0f} h; later: {PAGE}?job_id={sess.job_id or '...'})")


def without_paths(obj, data_path: str, *more: str):
    """`obj` (a status answer) with the server's folders in its texts named, not spelled out:
    <report_path>/x, <printer_data>/config/..., ~/... (an error message, a preflight finding)."""
    named = [(m, "<report_path>") for m in more if m] + ([(data_path, "<printer_data>")] if data_path else [])
    subs = {(q.rstrip("/"), tag) for p, tag in named for q in (p, os.path.realpath(p))}
    subs = sorted(subs, key=lambda t: -len(t[0]))       # the longest first: report_path lies in printer_data
    home = os.path.expanduser("~")

    def fix(v):
        if isinstance(v, str):
            for p, tag in subs:
                if p:
                    v = v.replace(p, tag)
            if home and home != "/":
                v = v.replace(home + "/", "~/")
            return v
        if isinstance(v, dict):
            return {k: fix(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [fix(x) for x in v]
        return v

    return fix(obj)


def _read(path: str) -> bytes:
    with open(path, "rb") as fh:
        return fh.read()
