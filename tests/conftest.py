"""Shared fixtures: real G-code (the slicer corpus and PrusaSlicer slices of the paper's bellows)."""
from __future__ import annotations

import gzip
import os
import shutil
import subprocess
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
DATA = HERE / "data"
CORPUS = DATA / "corpus"
PACKAGE_DATA = HERE.parent / "clp_klipper" / "data"
BELLOW_STL = DATA / "bellow_actuator.stl"

CORPUS_FILES = sorted(p.name[: -len(".gz")] for p in CORPUS.glob("*.gcode.gz"))


def _need(tool: str) -> str:
    path = shutil.which(tool)
    if path:
        return path
    msg = f"{tool} is not installed: `./run test` installs it (Debian package)"
    if os.environ.get("CI"):
        pytest.fail(msg)
    pytest.skip(msg)


@pytest.fixture(scope="session")
def data_cache(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("clp-data")


@pytest.fixture(scope="session")
def corpus(data_cache):
    """corpus("cura591_k1max.gcode") -> Path of the unpacked real slicer file."""

    def get(name: str) -> Path:
        out = data_cache / name
        if not out.exists():
            with gzip.open(CORPUS / f"{name}.gz", "rb") as src, open(out, "wb") as dst:
                shutil.copyfileobj(src, dst)
        return out

    return get


@pytest.fixture(scope="session")
def bundled_bellow(data_cache):
    """bundled_bellow(0.2) -> Path of the PrusaSlicer bellows file shipped with the package."""

    def get(height: float) -> Path:
        out = data_cache / f"bundled_bellow_{height}.gcode"
        if not out.exists():
            with gzip.open(PACKAGE_DATA / f"bellow_{height}.gcode.gz", "rb") as src, open(out, "wb") as dst:
                shutil.copyfileobj(src, dst)
        return out

    return get


@pytest.fixture(scope="session")
def slice_bellow(data_cache):
    """slice_bellow(0.2, relative_e=True) -> Path: the bellows sliced now by Debian's prusa-slicer."""
    cache: dict = {}

    def get(height: float = 0.2, relative_e: bool = True, extra: tuple[str, ...] = ()) -> Path:
        key = (height, relative_e, extra)
        if key in cache:
            return cache[key]
        exe = _need("prusa-slicer")
        tag = f"{height}_{'rel' if relative_e else 'abs'}_{abs(hash(extra)) % 10**8 if extra else 'std'}"
        out = data_cache / f"bellow_{tag}.gcode"
        cmd = [exe, "--export-gcode", "--layer-height", str(height), "--first-layer-height", str(height),
               "--nozzle-diameter", "0.4", "--filament-diameter", "1.75", "--gcode-flavor", "marlin2",
               "--bed-shape", "0x0,250x0,250x210,0x210", "--center", "125,105",
               "--temperature", "220", "--bed-temperature", "50"]
        if relative_e:
            cmd += ["--use-relative-e-distances", "--layer-gcode", "G92 E0"]
        cmd += list(extra) + ["--output", str(out), str(BELLOW_STL)]
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        if res.returncode != 0 or not out.exists():
            pytest.fail(f"prusa-slicer failed: {res.stdout[-800:]} {res.stderr[-800:]}")
        cache[key] = out
        return out

    return get
