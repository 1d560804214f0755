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
_TOKEN = _DIGIT.copy()
_TOKEN[ord(".")] = True
_SIGN = np.zeros(256, bool)
_SIGN[ord("-")] = _SIGN[ord("+")] = True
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
    ok = pos < limit
    out = np.zeros(len(pos), np.uint8)
    out[ok] = arr[pos[ok]]
    return out


@dataclass
class Kinds:
    kind: np.ndarray     # uint8 per line
    gnum: np.ndarray     # int16 per line, G number of row lines (-1 otherwise)
    cs: np.ndarray       # content start per line (after leading blanks / N-word)
    ce: np.ndarray       # content end per line (start of a comment or the line end)


def classify(arr: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> Kinds:
    """Kind of every line in starts/ends (a slice of the line table)."""
    cs = starts.copy()
    b0 = _gather(arr, cs, ends)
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
        b0 = _gather(arr, cs, ends)
    b1 = _gather(arr, cs + 1, ends)
    b2 = _gather(arr, cs + 2, ends)
    b3 = _gather(arr, cs + 3, ends)
    up0 = b0 & 0xDF
    kind = np.full(len(cs), K_OTHER, np.uint8)
    blank = (cs >= ends) | (b0 == 13)
    kind[blank] = K_BLANK
    kind[b0 == 59] = K_COMMENT
    isg = (up0 == 71) & _DIGIT[b1]
    d1 = b1.astype(np.int16) - 48
    d2 = b2.astype(np.int16) - 48
    one = isg & ~_DIGIT[b2]
    two = isg & _DIGIT[b2] & ~_DIGIT[b3]
    gnum = np.full(len(cs), -1, np.int16)
    gnum[one] = d1[one]
    gnum[two] = d1[two] * 10 + d2[two]
    row = np.isin(gnum, ROW_GNUMS)
    kind[row] = K_ROW
    gnum[~row] = -1
    # content end: first ';' at or after the content start, if before the line end
    lo, hi = (int(starts[0]), int(ends[-1])) if len(starts) else (0, 0)
    semi = np.flatnonzero(arr[lo:hi] == 59) + lo
    ce = ends.copy()
    if len(semi):
        k = np.searchsorted(semi, cs)
        has = k < len(semi)
        sp = np.where(has, semi[np.minimum(k, len(semi) - 1)], hi + 1)
        ce = np.minimum(ce, sp)
    return Kinds(kind, gnum, cs, ce)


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


def parse_words(arr: np.ndarray, lines: Lines, l0: int, l1: int, kinds: Kinds, line_no0: int = 1):
    """Word table of the row lines among lines l0..l1 (indices into `lines`).

    Returns (row_line, gnum, cols, named): row_line are line indices, cols (n, 9) float64
    with NaN where the word is absent, named (n, 9) bool where the letter is present
    (G28 X without a number names an axis). Malformed numbers raise GcodeError naming the line.
    """
    ends = lines.ends[l0:l1]
    kind = kinds.kind
    rows = np.flatnonzero(kind == K_ROW)
    nrow = len(rows)
    cols = np.full((nrow, NCOL), np.nan)
    named = np.zeros((nrow, NCOL), bool)
    if nrow == 0:
        return rows + l0, kinds.gnum[rows], cols, named
    lo, hi = int(lines.starts[l0]), int(ends[-1])
    seg = arr[lo:hi]
    cand = np.flatnonzero(_LETTER[seg])
    if len(cand) and cand[0] == 0:
        cand = cand[1:]
    cand = cand[_PREV_OK[seg[cand - 1]]] + lo
    li = np.searchsorted(ends, cand)          # local line index of each candidate
    rowmap = np.full(len(ends), -1, np.int64)
    rowmap[rows] = np.arange(nrow)
    r = rowmap[li]
    keep = (r >= 0) & (cand < kinds.ce[li]) & (cand >= kinds.cs[li] + 2)
    cand, r, li = cand[keep], r[keep], li[keep]
    col = _LETTER[arr[cand]].astype(np.int64) - 1
    vals, ok = parse_numbers(arr, cand + 1, kinds.ce[li])
    named[r, col] = True
    g = kinds.gnum[rows]
    bad = np.flatnonzero(~ok)
    if len(bad):
        # a letter without a number is fine only for G28 (axes to home)
        isg28 = g[r[bad]] == 28
        real = bad[~isg28]
        if len(real):
            i = real[0]
            ln = int(li[i]) + l0 + line_no0
            line = bytes(arr[lines.starts[li[i] + l0]:ends[li[i]]]).decode("utf-8", "replace").strip()
            raise GcodeError(f"malformed number after {WORDS[col[i]]} in {line!r}", line=ln)
        vals[bad] = np.nan
    cols[r, col] = vals
    return rows + l0, g, cols, named


def parse_numbers(arr: np.ndarray, pos: np.ndarray, limit: np.ndarray):
    """Vectorised parse of the numbers starting at pos (each ends before limit).

    Returns (values, ok); ok is False where no well-formed number starts at pos.
    """
    n = len(pos)
    vals = np.full(n, np.nan)
    ok = np.zeros(n, bool)
    if n == 0:
        return vals, ok
    N = len(arr)
    inner = pos + W <= N
    idx = np.flatnonzero(inner)
    win = np.lib.stride_tricks.sliding_window_view(arr, W)[pos[idx]] if N >= W else np.zeros((0, W), np.uint8)
    lim = (limit[idx] - pos[idx])[:, None]
    k = np.arange(W)
    tok = _TOKEN[win]
    tok[:, 0] |= _SIGN[win[:, 0]]
    tok &= k < lim
    full = tok.all(axis=1)
    L = np.argmin(tok, axis=1)
    L[full] = W
    digits = (_DIGIT[win] & (k < L[:, None])).sum(axis=1)
    dots = ((win == 46) & (k < L[:, None])).sum(axis=1)
    good = (digits > 0) & (dots <= 1) & ~full
    gi = np.flatnonzero(good)
    if len(gi):
        w = win[gi] * (k < L[gi, None])
        vals[idx[gi]] = w.view(f"S{W}").ravel().astype(np.float64)
        ok[idx[gi]] = True
    # slow path: long numbers, the end of the buffer, and anything odd (reported as not ok)
    slow = np.concatenate([idx[full], np.flatnonzero(~inner)])
    for i in slow:
        v, ln = _parse_slow(arr, int(pos[i]), int(limit[i]))
        if ln:
            vals[i], ok[i] = v, True
    return vals, ok
