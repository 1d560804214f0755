"""Byte-level scanning of G-code with numpy: lines, line kinds, and the words of motion lines.

No per-line Python objects: newlines are found with numpy, lines are classified by their
first bytes, and the numbers of every motion word (X Y Z E F I J R P) are parsed in one
vectorised pass. Only the rare lines that are neither motion nor comment (M-codes, macros)
are handed to Python one by one (`other_lines`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import GcodeError

# columns of the word table
WORDS = "XYZEFIJRP"
CX, CY, CZ, CE, CF, CI, CJ, CR, CP = range(9)
NCOL = len(WORDS)

# line kinds
K_BLANK, K_COMMENT, K_ROW, K_OTHER = 0, 1, 2, 3
# G numbers kept in the row table: motion and the position-setting commands
ROW_GNUMS = (0, 1, 2, 3, 28, 92)

W = 10  # longest number parsed vectorised; longer ones (rare) are parsed one by one

_LETTER = np.zeros(256, np.uint8)
for _i, _c in enumerate(WORDS):
    _LETTER[ord(_c)] = _i + 1
    _LETTER[ord(_c.lower())] = _i + 1
_PREV_OK = np.zeros(256, bool)
for _c in b" \t0123456789.":
    _PREV_OK[_c] = True
_DIGIT = np.zeros(256, bool)
_DIGIT[48:58] = True
_POW10 = 10.0 ** np.arange(256.0).clip(max=22)
_SPACE = np.zeros(256, bool)
_SPACE[[32, 9, 13]] = True


@dataclass
class Lines:
    starts: np.ndarray   # int64 byte offset of each line
    ends: np.ndarray     # int64 offset of the line's newline (or len(data) for a last line without one)

    @property
    def n(self) -> int:
        return len(self.starts)


def as_array(data) -> np.ndarray:
    return np.frombuffer(data, np.uint8)


def line_table(arr: np.ndarray) -> Lines:
    ends = np.flatnonzero(arr == 10)
    n = len(arr)
    if n and (len(ends) == 0 or ends[-1] != n - 1):
        ends = np.append(ends, n)
    starts = np.empty_like(ends)
    if len(ends):
        starts[0] = 0
        starts[1:] = ends[:-1] + 1
    return Lines(starts, ends)


def _gather(arr: np.ndarray, pos: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """arr[pos] where pos < limit, else 0 (safe at the end of the buffer)."""
    if not len(arr):
        return np.zeros(len(pos), np.uint8)
    out = arr[np.minimum(pos, len(arr) - 1)]
    out *= pos < limit                  # no masked gather: those are slow
    return out


def _head4(arr: np.ndarray, cs: np.ndarray, ends: np.ndarray):
    """The first 4 bytes from each content start: b0 (0 for an empty line) and arr[min(cs + k, end)]
    for k = 1..3, gathered as one 4-byte word per line."""
    N = len(arr)
    top = N - 1
    if N < 4 or not arr.flags.c_contiguous:
        return (_gather(arr, cs, ends), arr[np.minimum(cs + 1, top)], arr[np.minimum(cs + 2, top)],
                arr[np.minimum(cs + 3, top)])
    words = np.ndarray(shape=(N - 3,), dtype="<u4", buffer=arr, strides=(1,))
    w = words[np.minimum(cs, N - 4)].view(np.uint8).reshape(len(cs), 4)
    for i in np.flatnonzero(cs > N - 4).tolist():       # the buffer's last bytes
        for k in range(4):
            w[i, k] = arr[min(int(cs[i]) + k, top)]
    b0 = w[:, 0] * (cs < ends)
    return b0, w[:, 1], w[:, 2], w[:, 3]


@dataclass
class Kinds:
    kind: np.ndarray     # uint8 per line
    gnum: np.ndarray     # int16 per line, G number of row lines (-1 otherwise)
    cs: np.ndarray       # content start per line (after leading blanks / N-word)
    ce: np.ndarray       # content end per line (start of a comment or the line end)
    semi: np.ndarray | None = None   # offsets of every ';' in the lines' bytes


def classify(arr: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> Kinds:
    """Kind of every line in starts/ends (a slice of the line table)."""
    cs = starts.copy()
    b0, b1, b2, b3 = _head4(arr, cs, ends)
    # rare: leading blanks or an N line number: move the content start in Python
    odd = np.flatnonzero(_SPACE[b0] | (b0 == 78) | (b0 == 110))
    for i in odd:
        p, e = int(cs[i]), int(ends[i])
        while p < e and arr[p] in (32, 9, 13):
            p += 1
        if p < e and arr[p] in (78, 110):  # N123 ...
            q = p + 1
            while q < e and 48 <= arr[q] <= 57:
                q += 1
            if q > p + 1:
                p = q
                while p < e and arr[p] in (32, 9):
                    p += 1
        cs[i] = p
    if len(odd):
        b0, b1, b2, b3 = _head4(arr, cs, ends)
    # bytes after the content start: past a line's end they are its newline or (only when a
    # digit came before, which cannot happen past the newline) never looked at; only the
    # file's last line, without a newline, needs the bounds check
    N = len(arr)
    if len(cs) and ends[-1] >= N:
        for b, k in ((b1, 1), (b2, 2), (b3, 3)):
            if cs[-1] + k >= ends[-1]:
                b[-1] = 0
    up0 = b0 & 0xDF
    d1 = b1 - np.uint8(48)
    d2 = b2 - np.uint8(48)
    dig1, dig2 = d1 < 10, d2 < 10
    dig3 = (b3 - np.uint8(48)) < 10
    isg = (up0 == 71) & dig1
    one = isg & ~dig2 & (d1 <= 3)                       # G0..G3
    g2 = d1.astype(np.int16) * 10 + d2
    two = isg & dig2 & ~dig3 & ((g2 <= 3) | (g2 == 28) | (g2 == 92))  # G00..G03, G28, G92
    row = one | two
    # the kinds exclude each other (a row starts with G, a comment with ';'), so they add up
    blank = (cs >= ends) | (b0 == 13)
    kind = np.full(len(cs), K_OTHER, np.uint8)
    kind -= blank.view(np.uint8) * np.uint8(K_OTHER - K_BLANK)
    kind -= (b0 == 59).view(np.uint8) * np.uint8(K_OTHER - K_COMMENT)
    kind -= row.view(np.uint8) * np.uint8(K_OTHER - K_ROW)
    gnum = d1.astype(np.int16) + 1
    gnum *= one
    gnum += (g2 + 1) * two
    gnum -= 1
    # content end: first ';' at or after the content start, if before the line end
    lo, hi = (int(starts[0]), int(ends[-1])) if len(starts) else (0, 0)
    semi = np.flatnonzero(arr[lo:hi] == 59) + lo
    ce = ends.copy()
    if len(semi):
        # the line of each ';' (fewer than lines), and the first of a line's at or after its
        # content start (a ';' before it lies in the leading blanks: none there)
        sl = np.searchsorted(ends, semi)
        ok = np.flatnonzero(semi >= cs[sl])
        sl, sv = sl.take(ok), semi.take(ok)
        first = np.flatnonzero(np.r_[True, sl[1:] != sl[:-1]]) if len(sl) else ok
        ce[sl.take(first)] = sv.take(first)
    return Kinds(kind, gnum, cs, ce, semi)


def _parse_slow(arr: np.ndarray, p: int, e: int) -> tuple[float, int]:
    """Parse the number starting at p (up to e); returns (value, length) or (nan, 0)."""
    q = p
    if q < e and arr[q] in (43, 45):
        q += 1
    while q < e and (48 <= arr[q] <= 57 or arr[q] == 46):
        q += 1
    txt = bytes(arr[p:q])
    try:
        return float(txt), q - p
    except ValueError:
        return float("nan"), 0


# bytes that open a slicer placeholder left unexpanded: {machine_depth}, [first_layer_temperature], <TEMP>
PLACEHOLDER_OPEN = frozenset(b"{[<")


def blank_table(seg: np.ndarray) -> tuple[np.ndarray, np.ndarray, Lines]:
    """The blanks of seg (offsets of the bytes <= 32), which of them are newlines, and the line table.

    One scan serves both the line table and the word search of `parse_words` (words follow
    a blank), so the bytes are compared once."""
    blanks = np.flatnonzero(seg <= 32)
    isnl = seg[blanks] == 10
    ends = blanks[isnl]
    n = len(seg)
    if n and (len(ends) == 0 or ends[-1] != n - 1):
        ends = np.append(ends, n)
    starts = np.empty_like(ends)
    if len(ends):
        starts[0] = 0
        starts[1:] = ends[:-1] + 1
    return blanks, isnl, Lines(starts, ends)


def parse_words(arr: np.ndarray, lines: Lines, l0: int, l1: int, kinds: Kinds, line_no0: int = 1,
                placeholders: list | None = None, blanks: tuple | None = None):
    """Word table of the row lines among lines l0..l1 (indices into `lines`).

    Returns (row_line, gnum, cols, named): row_line are line indices, cols (9, n) float64
    with NaN where the word is absent, named (9, n) bool where the letter is present
    (G28 X without a number names an axis). Malformed numbers raise GcodeError naming the line.
    A word whose value is an unexpanded slicer placeholder (`Y{machine_depth}`) raises too,
    unless `placeholders` is a list: then the word is left out of the table (as if absent) and
    (line number, letter, line text) is appended to the list.
    `blanks`: (offsets from lines.starts[l0], is-newline) from `blank_table`, when the caller
    has them (then the line of each word comes from counting newlines, not a search).
    """
    ends = lines.ends[l0:l1]
    kind = kinds.kind
    rows = np.flatnonzero(kind == K_ROW)
    nrow = len(rows)
    cols = np.full((NCOL, nrow), np.nan)      # column-major: one word's values are contiguous
    named = np.zeros((NCOL, nrow), bool)
    if nrow == 0:
        return rows + l0, kinds.gnum[rows], cols, named
    lo, hi = int(lines.starts[l0]), int(ends[-1])
    seg = arr[lo:hi]
    # words follow a blank: find blanks (one cheap compare), keep those followed by a word letter
    li = None
    if blanks is None:
        cand = np.flatnonzero(seg <= 32) + 1
        cand = cand[cand < len(seg)]
    else:
        b, isnl = blanks
        m = int(np.searchsorted(b, len(seg) - 1))       # a blank's next byte inside seg
        cand = b[:m] + 1
        isnl = isnl[:m]
    code = _LETTER[seg[cand]]
    hit = np.flatnonzero(code)               # one index array, taken from three arrays
    if blanks is not None:
        # the line of a word = the newlines before its blank (a word after a newline starts
        # its line, where no word is read)
        nl = np.cumsum(isnl)
        nl -= isnl
        li = nl.take(hit)
    cand = cand.take(hit)
    cand += lo
    code = code.take(hit)
    # rare compact lines ("G1X10Y20"): their letters follow digits; found one line at a time
    gnum_r = kinds.gnum[rows]
    after = kinds.cs[rows] + np.where(gnum_r >= 10, 3, 2)
    after = np.minimum(after, len(arr) - 1)
    compact = np.flatnonzero((_LETTER[arr[after]] != 0) & (after < ends[rows]))
    if len(compact):
        extra = []
        for i in compact.tolist():
            a0, a1 = int(after[i]), int(kinds.ce[rows[i]])
            extra += [p for p in range(a0, a1) if _LETTER[arr[p]] and _PREV_OK[arr[p - 1]] and arr[p - 1] > 32]
        cand = np.unique(np.concatenate([cand, np.array(extra, np.int64)]))
        code = _LETTER[arr[cand]]
        li = None
    if li is None:
        li = np.searchsorted(ends, cand)          # local line index of each candidate
    # a word counts on a row line, after its G word, before its comment
    first = np.full(len(ends), np.iinfo(np.int64).max)
    first[rows] = kinds.cs[rows] + 2
    keep = np.flatnonzero((cand >= first[li]) & (cand < kinds.ce[li]))
    cand, li = cand.take(keep), li.take(keep)
    rowmap = np.full(len(ends), -1, np.int64)
    rowmap[rows] = np.arange(nrow)
    r = rowmap[li]
    col = code.take(keep).astype(np.int64) - 1
    vals, ok = parse_numbers(arr, cand + 1)
    flat = col * nrow + r                   # into the (9, n) tables, one index for both
    named.reshape(-1)[flat] = True
    g = kinds.gnum[rows]
    bad = np.flatnonzero(~ok)
    if len(bad):
        # a letter without a number is fine only for G28 (axes to home)
        isg28 = g[r[bad]] == 28
        real = bad[~isg28]
        if len(real) and placeholders is not None:
            nxt = arr[np.minimum(cand[real] + 1, len(arr) - 1)]
            ph = np.isin(nxt, list(PLACEHOLDER_OPEN))
            for i in real[ph].tolist():
                ln = int(li[i]) + l0 + line_no0
                line = bytes(arr[lines.starts[li[i] + l0]:ends[li[i]]]).decode("utf-8", "replace").strip()
                placeholders.append((ln, WORDS[col[i]], line))
            # the file's last line, without a newline, cut inside a number ("E." ): the cut is
            # reported by the index (truncation); the word is left out
            cut = (ends[li[real]] >= len(arr)) & ~ph
            named.reshape(-1)[flat[real[ph | cut]]] = False
            real = real[~(ph | cut)]
        if len(real):
            i = real[0]
            ln = int(li[i]) + l0 + line_no0
            line = bytes(arr[lines.starts[li[i] + l0]:ends[li[i]]]).decode("utf-8", "replace").strip()
            raise GcodeError(f"malformed number after {WORDS[col[i]]} in {line!r}", line=ln)
        vals[bad] = np.nan
    cols.reshape(-1)[flat] = vals
    return rows + l0, g, cols, named


W_ALL = 8  # bytes read for every number; the longer ones (few) read on to W


def _first8(arr: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(len(p), 8) bytes starting at each p (p + 8 <= len(arr)): gathered as one 8-byte word each,
    several times faster than rows of a sliding window."""
    if arr.flags.c_contiguous:
        words = np.ndarray(shape=(len(arr) - 7,), dtype="<u8", buffer=arr, strides=(1,))
        return words[p].view(np.uint8).reshape(len(p), 8)
    return np.lib.stride_tricks.sliding_window_view(arr, 8)[p]


def _horner_step(c, j: int, active, acc, frac, dots, anyd):
    """One byte column of `parse_numbers` (updates acc, frac, dots, anyd in place; returns active)."""
    dg = c - np.uint8(48)
    isd = dg < 10
    isdot = dg == 254                # '.'
    if j == 0:
        active = isd | isdot | active
    else:
        np.logical_and(active, isd | isdot, out=active)
    md = active & isd
    dots += active & isdot
    mdu = md.view(np.uint8)
    acc *= mdu * np.uint8(9) + np.uint8(1)
    acc += dg * mdu
    frac += mdu & dots
    if j < 3:
        anyd |= md
    return active


def parse_numbers(arr: np.ndarray, pos: np.ndarray, limit=None) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised parse of the numbers starting at pos: Horner's rule over the bytes, column by column.

    Returns (values, ok); ok is False where no well-formed number starts at pos. A number
    ends at the first byte that is not a digit or '.' (a sign only first), so a comment or
    the line end stops it without a limit.
    """
    n = len(pos)
    vals = np.full(n, np.nan)
    ok = np.zeros(n, bool)
    if n == 0:
        return vals, ok
    N = len(arr)
    inner = pos + W <= N
    idx = np.flatnonzero(inner) if not inner.all() else None
    p = pos if idx is None else pos[idx]
    # the first W_ALL bytes of every number; the rest only for the numbers still going on
    win = _first8(arr, p) if N >= W else np.zeros((0, W_ALL), np.uint8)
    cols = np.ascontiguousarray(win.T)
    del win
    m = len(p)
    c0 = cols[0]
    neg = c0 == 45
    sign = neg | (c0 == 43)
    # Horner's rule in plain arithmetic (masked numpy ops are slow): a byte that is not a
    # digit of the number multiplies by 1 and adds 0
    acc = np.zeros(m)                   # the digits as an integer (exact in float64 for W <= 15)
    frac = np.zeros(m, np.uint8)        # digits after the point
    dots = np.zeros(m, np.uint8)        # points seen (2 or more: malformed)
    anyd = np.zeros(m, bool)
    active = sign
    for j in range(W_ALL):
        active = _horner_step(cols[j], j, active, acc, frac, dots, anyd)
    more = np.flatnonzero(active)
    if len(more):
        # the same steps on the few numbers longer than W_ALL - 1 bytes
        pm = p[more]
        a_m, f_m, d_m, n_m = acc[more], frac[more], dots[more], anyd[more]
        act = active[more]
        for j in range(W_ALL, W):
            act = _horner_step(arr[pm + j], j, act, a_m, f_m, d_m, n_m)
        acc[more], frac[more], dots[more] = a_m, f_m, d_m
        active[more] = act
    long_ = active  # still inside a number after W bytes
    good = anyd & (dots <= 1) & ~long_
    v = acc / _POW10.take(frac)          # exact integer / exact power of ten: correctly rounded
    v *= 1.0 - 2.0 * neg
    if idx is None:
        vals[good] = v[good]
        ok[:] = good
        slow = np.flatnonzero(long_)
    else:
        vals[idx[good]] = v[good]
        ok[idx] = good
        slow = np.concatenate([idx[long_], np.flatnonzero(~inner)])
    # slow path: long numbers and the very end of the buffer
    for i in slow.tolist():
        val, ln = _parse_slow(arr, int(pos[i]), N)
        if ln:
            vals[i], ok[i] = val, True
    return vals, ok
