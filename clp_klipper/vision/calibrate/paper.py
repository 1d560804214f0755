"""Writing the board for printing on paper: PNG with its DPI, a one-page PDF at true scale."""
from __future__ import annotations

import struct
import zlib

import numpy as np

from ...errors import CalibrationError


def png_bytes(gray: np.ndarray, dpi: float) -> bytes:
    """8-bit grayscale PNG with a pHYs chunk, so image viewers print it at true scale."""
    g = np.ascontiguousarray(gray, dtype=np.uint8)
    h, w = g.shape

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    raw = b"".join(b"\x00" + g[y].tobytes() for y in range(h))
    ppm = int(round(dpi / 0.0254))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
            + chunk(b"pHYs", struct.pack(">IIB", ppm, ppm, 1)) + chunk(b"IDAT", zlib.compress(raw, 6))
            + chunk(b"IEND", b""))


PAGES_MM = {"a4": (210.0, 297.0), "letter": (215.9, 279.4), "a3": (297.0, 420.0)}


def page_size(width_mm: float, height_mm: float, page: str) -> tuple[float, float]:
    """The page (mm, landscape when the board is wider than tall); refuses a board that does not fit."""
    pw, ph = PAGES_MM[page]
    if width_mm > height_mm:
        pw, ph = max(pw, ph), min(pw, ph)
    if width_mm > pw - 10 or height_mm > ph - 10:
        raise CalibrationError(f"a {width_mm:.0f}x{height_mm:.0f} mm board does not fit on {page} paper: use fewer or smaller squares, or --page a3")
    return pw, ph


def pdf_bytes(gray: np.ndarray, width_mm: float, height_mm: float, page: str = "a4", caption: str = "") -> bytes:
    """A one-page PDF with the image placed at exactly width_mm x height_mm, centred.

    Landscape is chosen when the image only fits that way. Hand-rolled (no
    dependency): one Flate-compressed DeviceGray image XObject and a caption.
    """
    pw, ph = page_size(width_mm, height_mm, page)
    pt = 72.0 / 25.4
    g = np.ascontiguousarray(gray, dtype=np.uint8)
    h, w = g.shape
    img = zlib.compress(g.tobytes(), 6)
    x0, y0 = (pw - width_mm) / 2 * pt, (ph - height_mm) / 2 * pt
    text = caption.replace("\\", "\\\\").replace("(", "\\(").replace(")", "\\)")
    content = (f"q {width_mm * pt:.4f} 0 0 {height_mm * pt:.4f} {x0:.4f} {y0:.4f} cm /Im0 Do Q\n"
               f"BT /F1 9 Tf {x0:.2f} {max(12.0, y0 - 20):.2f} Td ({text}) Tj ET\n").encode("latin-1", "replace")
    objs = [
        b"<< /Type /Catalog /Pages 2 0 R >>",
        b"<< /Type /Pages /Kids [3 0 R] /Count 1 >>",
        (f"<< /Type /Page /Parent 2 0 R /MediaBox [0 0 {pw * pt:.4f} {ph * pt:.4f}] "
         f"/Resources << /XObject << /Im0 4 0 R >> /Font << /F1 6 0 R >> >> /Contents 5 0 R >>").encode(),
        (f"<< /Type /XObject /Subtype /Image /Width {w} /Height {h} /ColorSpace /DeviceGray "
         f"/BitsPerComponent 8 /Interpolate false /Filter /FlateDecode /Length {len(img)} >>\nstream\n").encode() + img + b"\nendstream",
        f"<< /Length {len(content)} >>\nstream\n".encode() + content + b"endstream",
        b"<< /Type /Font /Subtype /Type1 /BaseFont /Helvetica >>",
    ]
    out = bytearray(b"%PDF-1.4\n%\xe2\xe3\xcf\xd3\n")
    offsets = []
    for i, body in enumerate(objs, 1):
        offsets.append(len(out))
        out += f"{i} 0 obj\n".encode() + body + b"\nendobj\n"
    xref = len(out)
    out += f"xref\n0 {len(objs) + 1}\n0000000000 65535 f \n".encode()
    out += b"".join(f"{o:010d} 00000 n \n".encode() for o in offsets)
    out += f"trailer\n<< /Size {len(objs) + 1} /Root 1 0 R >>\nstartxref\n{xref}\n%%EOF\n".encode()
    return bytes(out)
