"""The replay page (replay.html): what other detection settings would have changed on a print's frames."""
from __future__ import annotations

import os
from pathlib import Path
from string import Template

from ..errors import ClpError
from .charts import svg_defects_plot
from .common import BEFORE, LOST, REPLAY, REPLAY_HTML, REPLAY_THUMBS, REPORT_HTML, THUMB_WIDTH, esc, write_atomic
from .frames import frame_geometry, is_full, defect_marks, make_thumbnail
from .page import asset, stat_card, page
from .reading import LayerRow, layer_rows, load_report
from .sources import load_calibration

REPLAY_BODY = Template(asset("replay_body.html"))

def render_replay(res: dict, report_dir: Path) -> str:
    """replay.html: what other settings would have changed on this print's frames."""
    s = res.get("summary", {})
    layers = res.get("layers", [])
    rows = [LayerRow(index=l["index"], z=l.get("z"), judged=l["change"] != "not replayable",
                     before=l["recorded"].get("defects"), after=(l.get("replay") or {}).get("defects"),
                     passes=0, corrected=False, escalated=False, frames=l.get("frames", []), durations={},
                     added_s=0.0, defects=[]) for l in layers]
    rs, ns = res.get("recorded_settings", {}), res.get("replay_settings", {})
    series = (("recorded at the first inspection (bars)", BEFORE, [r.before for r in rows]),
              ("judged again with the new settings (marks)", REPLAY, [r.after if r.judged else None for r in rows]))
    cards = "".join([
        stat_card("Layers corrected", f'{s.get("corrected_recorded", 0)} → {s.get("corrected_replay", 0)}',
              f'{s.get("newly_corrected", 0)} newly, {s.get("no_longer_corrected", 0)} no longer'),
        stat_card("Defects at first inspection", f'{s.get("defects_recorded", 0)} → {s.get("defects_replay", 0)}',
              f'{s.get("defects_found", 0)} found, {s.get("defects_lost", 0)} lost'),
        stat_card("Layers replayed", f'{s.get("replayed", 0)} of {s.get("layers", 0)}',
              f'{s.get("not_replayable", 0)} without a frame to judge' if s.get("not_replayable") else "every layer"),
        stat_card("Baseline", f'{s.get("baseline_agrees", 0)} of {s.get("replayed", 0)}',
              "layers whose recorded count the saved frames reproduce with the recorded settings"),
    ])
    keys = sorted(set(rs.get("detect", {})) | set(ns.get("detect", {})))
    srows = [("decision threshold (defects)", rs.get("threshold"), ns.get("threshold"))]
    srows += [(f"detect.{k}", rs.get("detect", {}).get(k, "default"), ns.get("detect", {}).get(k, "default")) for k in keys]
    if ns.get("profile") != rs.get("profile"):
        srows.append(("profile", rs.get("profile") or "none", ns.get("profile") or "none"))
    chg = ' <span class="tag chg">changed</span>'
    settings = ('<table><thead><tr><th scope="col">Setting</th><th scope="col">Recorded</th><th scope="col">Replayed</th></tr></thead><tbody>'
                + "".join(f'<tr><th scope="row">{esc(k)}</th><td>{esc(a)}</td><td>{esc(b)}{chg if a != b else ""}</td></tr>'
                          for k, a, b in srows)
                + "</tbody></table>")
    changed = [(l, r) for l, r in zip(layers, rows) if l["change"] in ("newly corrected", "no longer corrected")
               or l.get("found") or l.get("lost")]
    body_rows = []
    try:
        rep = load_report(report_dir)
        by_index = {r.index: r for r in layer_rows(rep)}
        cam = load_calibration(rep, report_dir)
    except (ClpError, OSError):
        by_index, cam = {}, None
    for l, r in changed:
        rp = l.get("replay") or {}
        tag = {"newly corrected": '<span class="tag fix">newly corrected</span>',
               "no longer corrected": '<span class="tag ok">no longer corrected</span>'}.get(
            l["change"], '<span class="tag nj">decision unchanged</span>')
        if l.get("from_recording"):
            tag += '<span class="tag nj">from the recording</span>'
        frames = _replay_frame_html(by_index.get(r.index), l, report_dir, cam)
        body_rows.append(
            f'<tr><th scope="row">{r.index}</th><td class="num">{"" if r.z is None else f"{r.z:.2f}"}</td>'
            f'<td class="num">{esc(l["recorded"].get("defects"))}</td><td class="num">{esc((l.get("baseline") or {}).get("defects"))}</td>'
            f'<td class="num">{esc(rp.get("defects"))}</td>'
            f'<td class="num">{len(l.get("found", []))}</td><td class="num">{len(l.get("lost", []))}</td>'
            f'<td>{tag} <span class="muted">{esc(l.get("note", ""))}</span></td>'
            f'<td><div class="frames">{frames}</div></td></tr>')
    table = ('<div class="scroll"><table><thead><tr><th scope="col">Layer</th><th scope="col" class="num">Z (mm)</th>'
             '<th scope="col" class="num">Recorded</th><th scope="col" class="num">Baseline</th><th scope="col" class="num">Replayed</th>'
             '<th scope="col" class="num">Found</th><th scope="col" class="num">Lost</th><th scope="col">Decision</th>'
             '<th scope="col">First photo</th></tr></thead><tbody>' + "".join(body_rows) + "</tbody></table></div>"
             ) if body_rows else '<p class="empty">No layer changes with these settings.</p>'
    missing = [l for l in layers if l["change"] == "not replayable"]
    miss = ("<details><summary>" + f"{len(missing)} layer(s) could not be replayed</summary><ul>"
            + "".join(f'<li>layer {l["index"]}: {esc(l.get("note", ""))}</li>' for l in missing[:500]) + "</ul></details>") if missing else ""
    name = Path(str(res.get("file") or "print")).name
    thr = ns.get("threshold")
    plot = svg_defects_plot(rows, thr, series=series, ticks_for_later=True, mark_ironed=False,
                            aria="Defects per layer as recorded and as judged again, against layer height")
    body = REPLAY_BODY.substitute(name=esc(name), report_html=REPORT_HTML, cards=cards, settings=settings,
                                  defects_plot=plot, table=table, missing=miss)
    return page(f"Replay: {name}", body)


def _replay_frame_html(row: LayerRow | None, layer: dict, report_dir: Path, cam) -> str:
    """The first inspection's photo with what the replay saw circled (purple) and what it
    lost (teal); a new thumbnail every replay (the settings differ each time)."""
    if row is None:
        return '<span class="muted">no frame</span>'
    crops = [f for f in row.frames if Path(f).stem.lower().endswith("_raw")] or [f for f in row.frames if is_full(f)]
    if not crops or not (report_dir / crops[0]).is_file():
        return '<span class="muted">no frame</span>'
    name = crops[0]
    geo = frame_geometry(row, name) if cam is not None else None
    marks = []
    if geo is not None:
        _, pose, off = geo
        seen = (layer.get("replay") or {}).get("located") or []
        marks = defect_marks(cam, row.z, pose, off, seen, REPLAY) + defect_marks(cam, row.z, pose, off, layer.get("lost") or [], LOST)
    stem = Path(name).stem + ".jpg"
    thumb, ann = Path(REPLAY_THUMBS) / stem, Path(REPLAY_THUMBS) / ("full_" + stem)
    ok = make_thumbnail(report_dir / name, report_dir / thumb, marks=marks, annotated=report_dir / ann if marks else None,
                        newer_than=float("inf"))
    src = thumb.as_posix() if ok else Path(name).as_posix()
    href = ann.as_posix() if ok and marks else Path(name).as_posix()
    n_seen = len((layer.get("replay") or {}).get("located") or [])
    alt = f"Layer {row.index} first photo, {n_seen} defect(s) seen by the replay circled, {len(layer.get('lost') or [])} lost"
    return (f'<figure class="frame"><a href="{esc(href)}" title="open the full-size frame"><img src="{esc(src)}" '
            f'alt="{esc(alt)}" loading="lazy" width="{THUMB_WIDTH}"></a><figcaption>replayed · '
            f'<a href="{esc(Path(name).as_posix())}">original</a></figcaption></figure>')


def write_replay_html(report_dir: str | os.PathLike, result: dict) -> Path:
    d = Path(report_dir)
    out = d / REPLAY_HTML
    write_atomic(out, render_replay(result, d).encode("utf-8"))
    return out
