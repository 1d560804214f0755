"""install.sh / uninstall.sh against a fake home laid out like a real Klipper host:
printer_data with the user's own config, a Moonraker package folder laid out like a
virtual environment's site-packages, and the real Moonraker environment from PyPI
(.stack/moonraker, made by ./run). Never this machine's own home."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
STACK = Path(os.environ.get("CLP_STACK", REPO / ".stack"))
MR_VENV = STACK / "moonraker"

PRINTER_CFG = """# the user's own printer.cfg
[include mainsail.cfg]

[printer]
kinematics: cartesian
max_velocity: 300

[gcode_macro PAUSE]
rename_existing: PAUSE_BASE
gcode:
  PAUSE_BASE
"""
MOONRAKER_CONF = """[server]
host: 0.0.0.0

[authorization]
trusted_clients:
  192.168.0.0/16

[update_manager mainsail]
type: web
repo: mainsail-crew/mainsail
path: ~/mainsail
"""


def site_packages(venv: Path) -> Path:
    return next((venv / "lib").glob("python3*/site-packages"))


@pytest.fixture()
def fake_home(tmp_path):
    if not (MR_VENV / "bin" / "moonraker").exists():
        msg = "the Moonraker environment is missing: `./run test` makes it"
        pytest.fail(msg) if os.environ.get("CI") else pytest.skip(msg)
    home = tmp_path / "home"
    cfg = home / "printer_data" / "config"
    cfg.mkdir(parents=True)
    (cfg / "printer.cfg").write_text(PRINTER_CFG)
    (cfg / "moonraker.conf").write_text(MOONRAKER_CONF)
    site = home / "moonraker-site"
    shutil.copytree(site_packages(MR_VENV) / "moonraker", site / "moonraker", ignore=shutil.ignore_patterns("__pycache__", "clp_klipper.py"))
    return home


def run(action: str, home: Path, *extra: str) -> subprocess.CompletedProcess:
    script = REPO / "install" / f"{action}.sh"
    args = [str(script), "--printer-data", str(home / "printer_data"), "--moonraker", str(home / "moonraker-site"),
            "--moonraker-venv", str(MR_VENV), *extra]
    env = dict(os.environ, HOME=str(home))
    return subprocess.run(args, capture_output=True, text=True, env=env, timeout=600)


def snapshot(home: Path) -> dict[str, str]:
    out = {}
    for p in sorted(home.rglob("*")):
        # dot folders at the top (.cache, .rustup ...) are pip's and its build tools', not the installer's
        if p.relative_to(home).parts[0].startswith("."):
            continue
        if "__pycache__" in p.parts or "moonraker-site/moonraker/" in str(p) and not p.name.startswith("clp"):
            continue
        if p.is_symlink():
            out[str(p.relative_to(home))] = "-> " + os.readlink(p)
        elif p.is_file():
            out[str(p.relative_to(home))] = p.read_text(errors="replace")
    return out


def test_install_is_complete_idempotent_and_uninstall_undoes_it(fake_home):
    cfg = fake_home / "printer_data" / "config"
    before = snapshot(fake_home)
    res = run("install", fake_home)
    assert res.returncode == 0, res.stderr + res.stdout
    comp = fake_home / "moonraker-site" / "moonraker" / "components" / "clp_klipper.py"
    assert comp.is_symlink() and Path(os.readlink(comp)) == REPO / "install" / "moonraker" / "clp_klipper.py"
    assert (cfg / "clp.cfg").is_symlink() and Path(os.readlink(cfg / "clp.cfg")) == REPO / "macros" / "clp.cfg"
    assert (cfg / "clp_camera.yaml").is_file()
    printer = (cfg / "printer.cfg").read_text()
    assert printer.index("[include clp.cfg]") < printer.index("[printer]")
    assert PRINTER_CFG in printer  # the user's lines are all still there, in order
    conf = (cfg / "moonraker.conf").read_text()
    assert MOONRAKER_CONF.strip() in conf
    assert "[clp_klipper]" in conf and "[update_manager clp_klipper]" in conf
    assert f"path: {REPO}" in conf and f"virtualenv: {MR_VENV}" in conf
    assert list(cfg.glob("printer.cfg.clp-backup-*")) and list(cfg.glob("moonraker.conf.clp-backup-*"))
    # The package is importable from Moonraker's environment, with Moonraker's pyserial pin intact.
    py = MR_VENV / "bin" / "python"
    probe = subprocess.run([str(py), "-c", "import clp_klipper, serial; print(clp_klipper.__file__, serial.VERSION)"],
                           capture_output=True, text=True)
    assert probe.returncode == 0 and str(REPO) in probe.stdout and probe.stdout.split()[-1] == "3.4"

    installed = snapshot(fake_home)
    again = run("install", fake_home)
    assert again.returncode == 0 and "nothing changed" in again.stdout
    assert snapshot(fake_home) == installed  # a second run changes nothing, not even a backup

    out = run("uninstall", fake_home, "--no-pip")
    assert out.returncode == 0, out.stderr
    assert not comp.exists() and not (cfg / "clp.cfg").exists()
    assert (cfg / "printer.cfg").read_text() == PRINTER_CFG
    assert (cfg / "moonraker.conf").read_text() == MOONRAKER_CONF
    after = {k: v for k, v in snapshot(fake_home).items() if ".clp-backup-" not in k and not k.endswith("clp_camera.yaml")}
    assert after == before


def test_existing_sections_are_left_alone(fake_home):
    cfg = fake_home / "printer_data" / "config"
    mine = MOONRAKER_CONF + "\n[clp_klipper]\ncamera: v4l2:/dev/video0\nthreshold: 5\n"
    (cfg / "moonraker.conf").write_text(mine)
    (cfg / "printer.cfg").write_text("[include clp.cfg]\n" + PRINTER_CFG)
    res = run("install", fake_home, "--no-pip")
    assert res.returncode == 0, res.stderr
    assert (cfg / "moonraker.conf").read_text() == mine
    assert (cfg / "printer.cfg").read_text() == "[include clp.cfg]\n" + PRINTER_CFG
    assert "left as they are" in res.stdout


def test_wrong_folders_get_a_clear_error(fake_home, tmp_path):
    res = run("install", fake_home, "--no-pip", "--moonraker", str(tmp_path / "nowhere"))
    assert res.returncode == 1 and "no Moonraker components folder" in res.stderr
    shutil.rmtree(fake_home / "printer_data")
    res = run("install", fake_home, "--no-pip")
    assert res.returncode == 1 and "pass --printer-data" in res.stderr
