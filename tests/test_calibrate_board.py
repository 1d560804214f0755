"""The printable boards: images, PNG with its DPI, PDF at true scale, `clp calibrate board`."""
from __future__ import annotations

import re
import struct
import zlib

import cv2
import numpy as np
import pytest

from clp_klipper.cli import main
from clp_klipper.errors import CalibrationError
from clp_klipper.vision import calibrate as cal


def test_checker_image_has_the_squares_and_a_quiet_zone():
    spec = cal.BoardSpec("checker", 10, 7, 6.0)
    img = cal.board_image(spec, 20)
    assert img.shape == (9 * 20, 12 * 20)
    assert img[:20].min() == 255 and img[:, :20].min() == 255          # white border one square wide
    assert img[20 + 10, 20 + 10] == 0 and img[20 + 10, 40 + 10] == 255  # squares alternate from black
    ok, corners = cv2.findChessboardCorners(img, spec.inner)
    assert ok and len(corners) == 9 * 6


def test_charuco_image_is_detected_with_every_corner():
    spec = cal.BoardSpec("charuco", 7, 5, 8.0, 6.0)
    img = cal.board_image(spec, 60)
    found = cal.find_board(img, spec)
    assert found is not None
    img_pts, obj_pts = found
    assert len(img_pts) == 6 * 4
    # the corners sit where the image says: object mm -> image px is one square = 60 px, offset by the quiet zone
    expect = obj_pts[:, :2] / 8.0 * 60 + 60 - 0.5
    assert np.abs(img_pts - expect).max() < 1.0


def test_board_spec_refuses_nonsense():
    with pytest.raises(CalibrationError, match="squares"):
        cal.BoardSpec("checker", 2, 7, 6.0)
    with pytest.raises(CalibrationError, match="marker"):
        cal.BoardSpec("charuco", 7, 5, 6.0, 7.0)
    with pytest.raises(CalibrationError, match="unknown"):
        cal.BoardSpec("circles", 7, 5, 6.0)


def _png_chunks(data: bytes) -> dict:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    out, p = {}, 8
    while p < len(data):
        n, = struct.unpack(">I", data[p:p + 4])
        tag, body, crc = data[p + 4:p + 8], data[p + 8:p + 8 + n], data[p + 8 + n:p + 12 + n]
        assert struct.unpack(">I", crc)[0] == zlib.crc32(tag + body) & 0xFFFFFFFF
        out[tag] = body
        p += 12 + n
    return out


def test_png_decodes_to_the_image_and_states_its_dpi():
    spec = cal.BoardSpec("checker", 5, 4, 10.0)
    px, dpi = cal.board_dpi_square(spec.square_mm, 300)
    assert px == 118 and abs(px / dpi * 25.4 - 10.0) < 1e-9
    img = cal.board_image(spec, px)
    data = cal.png_bytes(img, dpi)
    back = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert np.array_equal(back, img)
    ppm_x, ppm_y, unit = struct.unpack(">IIB", _png_chunks(data)[b"pHYs"])
    assert unit == 1 and ppm_x == ppm_y and abs(ppm_x * 0.0254 - dpi) < 0.02


def test_pdf_places_the_image_at_true_size_and_its_xref_is_valid():
    spec = cal.BoardSpec("checker", 10, 7, 6.0)
    px, _ = cal.board_dpi_square(spec.square_mm, 600)
    img = cal.board_image(spec, px)
    w_mm, h_mm = img.shape[1] * 6.0 / px, img.shape[0] * 6.0 / px
    pdf = cal.pdf_bytes(img, w_mm, h_mm, "a4", "caption (with parens)")
    assert pdf.startswith(b"%PDF-1.4") and pdf.rstrip().endswith(b"%%EOF")
    # every xref offset points at its object
    start = int(re.search(rb"startxref\n(\d+)", pdf).group(1))
    assert pdf[start:start + 4] == b"xref"
    offs = [int(m) for m in re.findall(rb"(\d{10}) 00000 n", pdf)]
    for k, off in enumerate(offs, 1):
        assert pdf[off:].startswith(f"{k} 0 obj".encode())
    # the placement matrix scales the image to exactly w_mm x h_mm (1 pt = 25.4/72 mm)
    m = re.search(rb"q ([\d.]+) 0 0 ([\d.]+) ([\d.]+) ([\d.]+) cm /Im0 Do", pdf)
    assert abs(float(m.group(1)) * 25.4 / 72 - w_mm) < 1e-3 and abs(float(m.group(2)) * 25.4 / 72 - h_mm) < 1e-3
    # the image stream is the board itself
    im = re.search(rb"/Width (\d+) /Height (\d+).*?/Length (\d+) >>\nstream\n", pdf, re.S)
    n = int(im.group(3))
    raw = zlib.decompress(pdf[im.end():im.end() + n])
    assert np.array_equal(np.frombuffer(raw, np.uint8).reshape(img.shape), img)
    # landscape A4 media box, image centred
    box = [float(v) for v in re.search(rb"/MediaBox \[0 0 ([\d.]+) ([\d.]+)\]", pdf).groups()]
    assert abs(box[0] * 25.4 / 72 - 297) < 0.01 and abs(box[1] * 25.4 / 72 - 210) < 0.01
    assert abs(float(m.group(3)) * 2 + float(m.group(1)) - box[0]) < 0.01


def test_pdf_refuses_a_board_larger_than_the_page():
    with pytest.raises(CalibrationError, match="does not fit"):
        cal.pdf_bytes(np.zeros((10, 10), np.uint8), 400, 300, "a4")


def test_cli_board_writes_png_and_pdf(tmp_path, capsys):
    out = tmp_path / "b"
    assert main(["calibrate", "board", "-o", str(out), "--squares", "8x6", "--square-mm", "5", "--dpi", "300"]) == 0
    text = capsys.readouterr().out
    assert "8x6 squares of 5 mm" in text and "7x5 inner corners" in text
    img = cv2.imread(str(out) + ".png", cv2.IMREAD_GRAYSCALE)
    assert img.shape == ((6 + 2) * 59, (8 + 2) * 59)
    assert (tmp_path / "b.pdf").read_bytes().startswith(b"%PDF")
    assert main(["calibrate", "board", "-o", str(out), "--squares", "40x40", "--square-mm", "20"]) == 1
    assert "does not fit" in capsys.readouterr().err
