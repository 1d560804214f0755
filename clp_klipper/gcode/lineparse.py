"""A small G-code line tokenizer for rewriting lines exactly.

`parse_line` splits one line into command, words and comment, keeping each
number's original text, so a rewrite changes only the words it means to
change (`GLine.with_words`) and everything else is byte-for-byte the
slicer's. Two command shapes exist:

* classic: ``G1 X10.5 Y.2 E.0123 F1800 ; comment`` (also ``g1x10y2``, ``G01``,
  ``N12 G1 X1*57``): command ``G1``, words ``[("X", "10.5"), ...]``.
* extended (Klipper): ``EXCLUDE_OBJECT_START NAME=part_1``: command
  ``EXCLUDE_OBJECT_START``, words ``[("NAME", "part_1")]``.

Commands whose argument is free text (M117, M118, M23, ...) keep it in
`text` instead of words. Parsing never raises: a line that is neither shape
comes back with `command=None` and its text in `code`.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field

# Letter + optional signed number (Marlin allows "G1X10Y5" and lowercase letters).
_WORD = re.compile(r"([A-Za-z])\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)?")
_CLASSIC_HEAD = re.compile(r"\s*(?:[Nn]\s*\d+\s+)?([GgMmTtDd])\s*(\d+(?:\.\d+)?)")
_EXT_HEAD = re.compile(r"\s*([A-Za-z_][A-Za-z0-9_]*)(?=\s|$)")
_EXT_PARAM = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)=(\"[^\"]*\"|'[^']*'|\S*)")
_CHECKSUM = re.compile(r"\*\d+\s*$")
# Commands whose parameter is free text, not words.
TEXT_COMMANDS = frozenset({"M23", "M28", "M30", "M32", "M117", "M118", "M928", "M36"})


def _norm_number(num: str) -> str:
    """'01' -> '1', '1.0' stays '1.0' (G29.1 style subcodes keep their text)."""
    if "." in num:
        head, tail = num.split(".", 1)
        return f"{int(head)}.{tail}"
    return str(int(num))


@dataclass(slots=True)
class GLine:
    raw: str                                   # the line as given, without its line ending
    command: str | None = None                 # "G1", "M486", "T0", "EXCLUDE_OBJECT_START"; None: blank / comment only / unknown
    words: list[tuple[str, str]] = field(default_factory=list)  # (letter or NAME, value text) in order
    comment: str | None = None                 # text after ';' (None when there is no ';')
    extended: bool = False                     # Klipper NAME=VALUE command
    text: str = ""                             # free-text argument (M117 ...); the code part when command is None
    code: str = ""                             # the part before the comment, stripped

    # -- reading -------------------------------------------------------------
    def has(self, key: str) -> bool:
        key = key.upper()
        return any(k == key for k, _ in self.words)

    def text_of(self, key: str) -> str | None:
        key = key.upper()
        for k, v in self.words:
            if k == key:
                return v
        return None

    def get(self, key: str, default: float | None = None) -> float | None:
        """The word's value as a number; `default` when absent or empty ('G1 X' has none)."""
        v = self.text_of(key)
        if v is None or v == "":
            return default
        try:
            return float(v.strip("\"'"))
        except ValueError:
            return default

    def param(self, key: str, default: str | None = None) -> str | None:
        """An extended command's raw value (quotes removed)."""
        v = self.text_of(key)
        if v is None:
            return default
        if len(v) >= 2 and v[0] == v[-1] and v[0] in "\"'":
            return v[1:-1]
        return v

    @property
    def is_move(self) -> bool:
        return self.command in ("G0", "G1", "G2", "G3")

    # -- writing -------------------------------------------------------------
    def with_words(self, updates: dict[str, str | None], keep_comment: bool = True) -> str:
        """The line with some words replaced (value text), added (at the end) or removed (None).

        Untouched words keep their exact text; the comment is kept unless asked otherwise."""
        if self.command is None:
            raise ValueError("with_words needs a command line")
        ups = {k.upper(): v for k, v in updates.items()}
        out: list[tuple[str, str]] = []
        seen = set()
        for k, v in self.words:
            if k in ups:
                seen.add(k)
                if ups[k] is None:
                    continue
                out.append((k, ups[k]))
            else:
                out.append((k, v))
        for k, v in ups.items():
            if k not in seen and v is not None:
                out.append((k, v))
        return format_line(self.command, out, self.comment if keep_comment else None, extended=self.extended)


def format_line(command: str, words: list[tuple[str, str]] | dict[str, str], comment: str | None = None,
                extended: bool = False) -> str:
    items = list(words.items()) if isinstance(words, dict) else list(words)
    if extended:
        parts = [command] + [f"{k}={v}" for k, v in items]
    else:
        parts = [command] + [f"{k}{v}" for k, v in items]
    line = " ".join(parts)
    if comment is not None:
        line += f" ;{comment}"
    return line


def parse_line(line: str | bytes) -> GLine:
    if isinstance(line, (bytes, bytearray, memoryview)):
        line = bytes(line).decode("utf-8", "replace")
    raw = line.rstrip("\r\n")
    code, sep, comment = raw.partition(";")
    g = GLine(raw=raw, comment=comment if sep else None)
    code = _CHECKSUM.sub("", code).strip()
    g.code = code
    if not code:
        return g
    m = _CLASSIC_HEAD.match(code)
    if m and (m.end() == len(code) or code[m.end()] != "_"):
        g.command = m.group(1).upper() + _norm_number(m.group(2))
        rest = code[m.end():]
        if g.command in TEXT_COMMANDS:
            g.text = rest.strip()
            return g
        if g.command == "M486":
            # M486 S<id> | M486 A"name" | M486 T<count> | M486 C | M486 P<id> U<id>
            ma = re.search(r"[Aa]\s*(\"[^\"]*\"|\S.*)$", rest)
            if ma:
                g.words.append(("A", ma.group(1).strip()))
                rest = rest[: ma.start()]
        for wm in _WORD.finditer(rest):
            g.words.append((wm.group(1).upper(), wm.group(2) or ""))
        return g
    m = _EXT_HEAD.match(code)
    if m:
        g.command = m.group(1).upper()
        g.extended = True
        rest = code[m.end():]
        for pm in _EXT_PARAM.finditer(rest):
            g.words.append((pm.group(1).upper(), pm.group(2)))
        g.text = rest.strip()
        return g
    g.text = code
    return g


def fmt(v: float, digits: int = 3) -> str:
    """A number the way slicers write it: fixed digits, trailing zeros trimmed, no '-0'."""
    s = f"{v:.{digits}f}"
    if "." in s:
        s = s.rstrip("0").rstrip(".")
    if s in ("-0", ""):
        s = "0"
    return s
