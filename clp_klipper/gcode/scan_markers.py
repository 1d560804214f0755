"""The slicers' marker comments (layer changes, Z, feature types, widths, object labels), vectorised.

Comment lines are matched against the known keys by comparing their first bytes with numpy;
numeric values (`;Z:0.2`, `;WIDTH:0.45`, `;LAYER:-2`) are parsed with the word parser and
feature names (`;TYPE:External perimeter`) are deduplicated with `np.unique`, so a file
with a feature comment every few lines costs no Python per comment. Only the rare
comments with free text (object labels, Simplify3D layer lines) are read in Python.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from . import scan

# key codes
(K_LAYER_CHANGE, K_CHANGE_LAYER, K_LAYER_N, K_S3D_LAYER, K_Z, K_Z_HEIGHT, K_HEIGHT, K_LAYER_HEIGHT,
 K_TYPE, K_FEATURE, K_FEATURE_S3D, K_PRINTING, K_STOP, K_MESH, K_WIDTH, K_LINE_WIDTH, K_TOOL, K_BARE,
 K_NEXT_LAYER, K_KISS_LAYER, K_KISS_THICK, K_FEATURE_KISS) = range(1, 23)

_KEYS = [
    (K_LAYER_CHANGE, b"LAYER_CHANGE"), (K_CHANGE_LAYER, b"CHANGE_LAYER"), (K_LAYER_HEIGHT, b"LAYER_HEIGHT:"),
    (K_LAYER_N, b"LAYER:"), (K_S3D_LAYER, b"layer "), (K_Z_HEIGHT, b"Z_HEIGHT:"), (K_Z, b"Z:"),
    (K_HEIGHT, b"HEIGHT:"), (K_TYPE, b"TYPE:"), (K_FEATURE, b"FEATURE:"), (K_FEATURE_S3D, b"feature "),
    (K_PRINTING, b"printing object "), (K_STOP, b"stop printing object "), (K_MESH, b"MESH:"),
    (K_WIDTH, b"WIDTH:"), (K_LINE_WIDTH, b"LINE_WIDTH:"), (K_TOOL, b"tool H"),
    (K_KISS_LAYER, b"BEGIN_LAYER_OBJECT z="),
]
_BARE = [b"outer perimeter", b"inner perimeter", b"infill", b"solid layer", b"skirt", b"support",
         b"gap fill", b"bridge"]
NUMERIC = {K_LAYER_N, K_Z, K_Z_HEIGHT, K_HEIGHT, K_LAYER_HEIGHT, K_WIDTH, K_LINE_WIDTH}
STRING = {K_TYPE, K_FEATURE, K_FEATURE_S3D, K_FEATURE_KISS}
PYTHON = {K_S3D_LAYER, K_PRINTING, K_STOP, K_MESH, K_TOOL, K_KISS_LAYER}
FEATURES = (K_TYPE, K_FEATURE, K_FEATURE_S3D, K_BARE, K_FEATURE_KISS)


def _table(codes) -> np.ndarray:
    out = np.zeros(256, bool)
    out[list(codes)] = True
    return out


# key code -> is it numeric / a string / read in Python (a table lookup, not np.isin)
_IS_NUMERIC, _IS_STRING, _IS_PYTHON = _table(NUMERIC), _table(STRING | {K_BARE}), _table(PYTHON)
_NEXT_LAYER = b"; move to next layer ("
WIN = 26
SWIN = 40
_S3D_LAYER = re.compile(rb"^(-?\d+), Z = ([-\d.]+)")
_PRUSA21 = re.compile(rb"; move to next layer \((-?\d+)\)")
_KISS_LAYER = re.compile(rb"^([-\d.]+)(?:\s+z_thickness=([-\d.]+))?")
_KISS_PATH = np.frombuffer(b" Path'", np.uint8)


@dataclass
class Markers:
    line: list = field(default_factory=list)    # arrays of line indices (0-based)
    key: list = field(default_factory=list)
    num: list = field(default_factory=list)     # float value (NaN if none)
    sid: list = field(default_factory=list)     # index into strings (-1 if none)
    strings: list = field(default_factory=list)
    _sindex: dict = field(default_factory=dict)
    text: list = field(default_factory=list)    # (line, key, value str) for the free-text ones

    def intern(self, raw: list[bytes]) -> np.ndarray:
        out = np.empty(len(raw), np.int32)
        for i, b in enumerate(raw):
            s = b.split(b"\n", 1)[0].split(b"\x00", 1)[0].decode("latin-1").strip().lower()
            if s not in self._sindex:
                self._sindex[s] = len(self.strings)
                self.strings.append(s)
            out[i] = self._sindex[s]
        return out

    def add_chunk(self, arr, data, kinds, starts, line_base, lo, hi, with_widths=True) -> None:
        """Markers among the comment lines of one chunk (kinds/starts are the chunk's)."""
        ci = np.flatnonzero(kinds.kind == scan.K_COMMENT)
        if len(ci):
            self._comments(arr, kinds, ci, line_base, with_widths)
        # PrusaSlicer 2.1 writes its layer changes as trailing comments on the Z move (the text
        # starts at a ';': the chunk's semicolons are checked rather than all its bytes)
        if _has_next_layer(arr, kinds.semi, hi) and data.find(_NEXT_LAYER, lo, hi) >= 0:
            pos, vals = [], []
            for m in _PRUSA21.finditer(data, lo, hi):
                pos.append(m.start())
                vals.append(float(m.group(1)))
            li = np.searchsorted(starts, np.array(pos, np.int64), "right") - 1 + line_base
            self._push(li, np.full(len(li), K_NEXT_LAYER, np.int8), np.array(vals), np.full(len(li), -1, np.int32))

    def _push(self, line, key, num, sid) -> None:
        self.line.append(np.asarray(line, np.int64))
        self.key.append(np.asarray(key, np.int8))
        self.num.append(np.asarray(num, np.float64))
        self.sid.append(np.asarray(sid, np.int32))

    def _comments(self, arr, kinds, ci, line_base, with_widths) -> None:
        p0 = kinds.cs[ci] + 1
        sp = (_gather(arr, p0) == 32) & (p0 < len(arr))
        start = p0 + sp                    # where the key begins
        body = _windows(arr, start, WIN - 1)
        key = np.zeros(len(ci), np.int8)
        klen = np.zeros(len(ci), np.int64)
        # the first two bytes pick the candidates; the whole key is compared on those only
        two = body[:, 0].astype(np.uint16) << 8 | body[:, 1]
        for code, kb in _KEYS:
            if not with_widths and code in (K_WIDTH, K_LINE_WIDTH, K_TOOL):
                continue
            c = np.flatnonzero(two == (kb[0] << 8 | kb[1]))
            if not len(c):
                continue
            k = np.frombuffer(kb, np.uint8)
            c = c[(key[c] == 0) & np.all(body[c, :len(k)] == k, axis=1)]
            key[c] = code
            klen[c] = len(k)
        for kb in _BARE:
            c = np.flatnonzero(two == (kb[0] << 8 | kb[1]))
            if not len(c) or len(kb) >= body.shape[1] - 1:
                continue
            k = np.frombuffer(kb, np.uint8)
            nxt = body[c, len(k)]
            c = c[(key[c] == 0) & np.all(body[c, :len(k)] == k, axis=1) & ((nxt == 10) | (nxt == 13))]
            key[c] = K_BARE
            klen[c] = 0
        # KISSlicer names its features in quotes: `; 'Perimeter Path', 0.4 [feed mm/s], ...`
        # (only the names ending in " Path'": `; 'Destring Prime'` is a step inside a path)
        kq = np.flatnonzero((body[:, 0] == 39) & (key == 0))
        if len(kq):
            qb = _windows(arr, start[kq] + 1, SWIN)
            close = np.argmax(qb == 39, axis=1)
            found = (qb[np.arange(len(kq)), close] == 39) & (close >= 5)
            tail = np.stack([qb[np.arange(len(kq)), np.maximum(close - 5 + j, 0)] for j in range(6)], axis=1)
            c = kq[found & np.all(tail == _KISS_PATH, axis=1)]
            key[c] = K_FEATURE_KISS
            klen[c] = 1
        sel = np.flatnonzero(key)
        if len(sel) == 0:
            return
        key, klen, start, ci = key[sel], klen[sel], start[sel], ci[sel]
        vpos = start + klen
        vpos = vpos + (_gather(arr, vpos) == 32)          # "; Z_HEIGHT: 0.2"
        line = ci + line_base
        num = np.full(len(sel), np.nan)
        sid = np.full(len(sel), -1, np.int32)
        isnum = _IS_NUMERIC[key]
        if np.any(isnum):
            v, ok = scan.parse_numbers(arr, vpos[isnum])
            num[isnum] = v
        isstr = _IS_STRING[key]
        if np.any(isstr):
            sp_ = np.where(key[isstr] == K_BARE, start[isstr], vpos[isstr])
            sw = _windows(arr, sp_, SWIN)
            # cut at the line end
            nl = (sw == 10) | (sw == 13) | ((sw == 39) & (key[isstr] == K_FEATURE_KISS)[:, None])
            cut = np.where(nl.any(axis=1), np.argmax(nl, axis=1), SWIN)
            sw[np.arange(SWIN)[None, :] >= cut[:, None]] = 0
            u, inv = np.unique(sw.view(f"S{SWIN}").ravel(), return_inverse=True)
            sid[isstr] = self.intern(list(u))[inv]
        ispy = _IS_PYTHON[key]
        keep = ~ispy
        kiss_thick: list = []
        for i in np.flatnonzero(ispy).tolist():
            a = int(vpos[i])
            txt = bytes(arr[a:_line_end(arr, a)])
            if key[i] == K_S3D_LAYER:
                # `; layer 3, Z = 0.960`: layer number and Z from the text (one per layer)
                m = _S3D_LAYER.match(txt)
                if m:
                    num[i], sid[i], keep[i] = float(m.group(2)), int(m.group(1)), True
                continue
            if key[i] == K_KISS_LAYER:
                # `; BEGIN_LAYER_OBJECT z=0.294 z_thickness=0.294`: Z, and the height on the same line
                m = _KISS_LAYER.match(txt)
                if m:
                    try:
                        num[i], keep[i] = float(m.group(1)), True
                        if m.group(2):
                            kiss_thick.append((int(line[i]), float(m.group(2))))
                    except ValueError:
                        pass
                continue
            self.text.append((int(line[i]), int(key[i]), txt.decode("latin-1").strip()))
        self._push(line[keep], key[keep], num[keep], sid[keep])
        if kiss_thick:
            self._push([a for a, _ in kiss_thick], [K_KISS_THICK] * len(kiss_thick), [b for _, b in kiss_thick],
                       [-1] * len(kiss_thick))

    def finish(self):
        if not self.line:
            z = np.zeros(0)
            return z.astype(np.int64), z.astype(np.int8), z, z.astype(np.int32)
        line = np.concatenate(self.line)
        key = np.concatenate(self.key)
        num = np.concatenate(self.num)
        sid = np.concatenate(self.sid)
        o = np.argsort(line, kind="stable")
        return line[o], key[o], num[o], sid[o]


def _windows(arr, pos, width) -> np.ndarray:
    """(n, width) bytes starting at each pos; zeros past the end of the buffer.

    Gathered as 8-byte words (several times faster than rows of a sliding window); the
    rows near the buffer's end are copied one by one."""
    N = len(arr)
    k = -(-width // 8)
    if not arr.flags.c_contiguous or N < 8 * k:
        return _windows_rows(arr, pos, width)
    n = len(pos)
    inner = pos + 8 * k <= N
    words = np.ndarray(shape=(N - 7,), dtype="<u8", buffer=arr, strides=(1,))
    allin = bool(inner.all())
    pi = pos if allin else pos[inner]
    w = np.empty((len(pi), k), "<u8")
    for j in range(k):
        w[:, j] = words[pi + 8 * j]
    if allin:
        out = w.view(np.uint8).reshape(n, 8 * k)
    else:
        out = np.zeros((n, 8 * k), np.uint8)
        out[inner] = w.view(np.uint8).reshape(len(pi), 8 * k)
        for i in np.flatnonzero(~inner).tolist():
            a = int(pos[i])
            if a < N:
                m = min(width, N - a)
                out[i, :m] = arr[a:a + m]
    return out[:, :width] if 8 * k != width else out


def _windows_rows(arr, pos, width) -> np.ndarray:
    N = len(arr)
    out = np.zeros((len(pos), width), np.uint8)
    inner = pos + width <= N
    if N >= width:
        out[inner] = np.lib.stride_tricks.sliding_window_view(arr, width)[pos[inner]]
    for i in np.flatnonzero(~inner).tolist():
        a = int(pos[i])
        if a < N:
            out[i, :N - a] = arr[a:N]
    return out


def _has_next_layer(arr, semi, hi: int) -> bool:
    """Does "; move to next layer (" start at one of the semicolons (whole before hi)?"""
    if semi is None:
        return True
    n = len(_NEXT_LAYER)
    s = semi[semi + n <= hi]
    if not len(s):
        return False
    s = s[(arr[s + 1] == 32) & (arr[s + 2] == 109)]       # "; m"
    if not len(s):
        return False
    return bool(np.any(np.all(_windows(arr, s, n) == np.frombuffer(_NEXT_LAYER, np.uint8), axis=1)))


def _gather(arr, pos) -> np.ndarray:
    return arr[np.minimum(pos, len(arr) - 1)]


def _line_end(arr, a: int) -> int:
    seg = arr[a:a + 4096]
    nl = np.flatnonzero((seg == 10) | (seg == 13))
    return a + (int(nl[0]) if len(nl) else len(seg))
