"""Reading a print file's bytes: plain text memory-mapped, `.gcode.gz` unpacked in memory.

Every command that only reads G-code goes through `read_gcode`, so a directory, a missing
file, a gzip file and an unreadable one get the same clear messages everywhere. Commands
that write the file back (`clp prepare` in place) call `refuse_gzip_write` first.
"""
from __future__ import annotations

import gzip
import mmap
import os
import zlib

from ..errors import GcodeError

GZIP_MAGIC = b"\x1f\x8b"


def check_path(path: str) -> None:
    """A clear error for a path that is not a readable file (missing, a directory)."""
    if os.path.isdir(path):
        raise GcodeError("is a directory: give the path of the .gcode file inside it, not the folder", path=path)
    if not os.path.exists(path):
        raise GcodeError("no such file (give the path of a .gcode or .gcode.gz file)", path=path)


def is_gzip(path: str) -> bool:
    try:
        with open(path, "rb") as fh:
            return fh.read(2) == GZIP_MAGIC
    except OSError:
        return False


def read_gcode(path) -> bytes | mmap.mmap:
    """The file's G-code bytes: an mmap of a plain file (never modified), or a gzip file unpacked
    (recognised by its magic bytes or its .gz name)."""
    path = os.fspath(path)
    check_path(path)
    try:
        fh = open(path, "rb")
    except OSError as exc:
        raise GcodeError(f"cannot read ({exc.strerror})", path=path) from None
    with fh:
        if fh.read(2) == GZIP_MAGIC or path.endswith(".gz"):   # a .gz name that is not gzip: say so
            fh.seek(0)
            return _gunzip(fh, path)
        size = os.fstat(fh.fileno()).st_size
        if size == 0:
            raise GcodeError("empty file: nothing to index (export the G-code from the slicer again)", path=path)
        try:
            return mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError):  # not mappable (a pipe, some network file systems)
            fh.seek(0)
            return fh.read()


def _gunzip(fh, path: str) -> bytes:
    try:
        with gzip.GzipFile(fileobj=fh, mode="rb") as gz:
            return gz.read()
    except (OSError, EOFError, zlib.error) as exc:
        raise GcodeError(f"not a readable gzip file ({exc}): give the .gcode, or a complete .gcode.gz",
                         path=path) from None


def refuse_gzip_write(path) -> None:
    """Where a command would write the file back: a .gcode.gz cannot be edited in place."""
    path = os.fspath(path)
    if is_gzip(path) or path.endswith(".gz"):
        raise GcodeError("is gzip-compressed: it cannot be edited in place; unpack it first "
                         f"(gunzip -k {os.path.basename(path)}) or write elsewhere with -o OUT.gcode", path=path)
