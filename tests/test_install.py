"""install.sh / uninstall.sh against a fake home laid out like a real Klipper host:
printer_data with the user's own config, Klipper as a git checkout (~/klipper, the
default), a Moonraker package folder laid out like a virtual environment's site-packages,
and the real Moonraker environment from PyPI (.stack/moonraker, made by ./run). Never
this machine's own home."""
from __future__ import annotations

import configparser
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
STACK = Path(os.environ.get("CLP_STACK", REPO / ".stack"))
MR_VENV = STACK / "moonraker"
KLIPPY_VENV = STACK / "klippy"
EXTRA = REPO / "klippy" / "extras" / "clp_hold.py"
EXCLUDE_LINE = "klippy/extras/clp_hold.py"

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


def git(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["git", "-c", "init.defaultBranch=master", "-c", "user.name=t", "-c", "user.email=t@t",
                           *args], cwd=cwd, capture_output=True, text=True, check=True)


def fake_klipper_checkout(path: Path) -> Path:
    """A git checkout laid out like ~/klipper: klippy/extras with a tracked module, committed."""
    extras = path / "klippy" / "extras"
    extras.mkdir(parents=True)
    (extras / "__init__.py").write_text("# Package definition for the extras directory\n")
    (extras / "gcode_macro.py").write_text("# a tracked extra\n")
    (path / "klippy" / "klippy.py").write_text("# main\n")
    git("init", "-q", cwd=path)
    git("add", "-A", cwd=path)
    git("commit", "-q", "-m", "klipper", cwd=path)
    return path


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
    fake_klipper_checkout(home / "klipper")
    site = home / "moonraker-site"
    shutil.copytree(site_packages(MR_VENV) / "moonraker", site / "moonraker", ignore=shutil.ignore_patterns("__pycache__", "clp_klipper.py"))
    return home


def run(action: str, home: Path, *extra: str) -> subprocess.CompletedProcess:
    script = REPO / "install" / f"{action}.sh"
    args = [str(script), "--printer-data", str(home / "printer_data"), "--moonraker", str(home / "moonraker-site"),
            "--moonraker-venv", str(MR_VENV), *extra]
    env = dict(os.environ, HOME=str(home))
    return subprocess.run(args, capture_output=True, text=True, env=env, timeout=600)


def snapshot(home: Path) -> dict[str, object]:
    """Every file the installer may touch: links, and files' bytes and modes."""
    out: dict[str, object] = {}
    for p in sorted(home.rglob("*")):
        rel = p.relative_to(home)
        # dot folders at the top (.cache, .rustup ...) are pip's and its build tools', not the installer's
        if rel.parts[0].startswith("."):
            continue
        if "__pycache__" in p.parts or "moonraker-site/moonraker/" in str(p) and not p.name.startswith("clp"):
            continue
        if ".git" in rel.parts and not str(rel).endswith(".git/info/exclude"):
            continue  # git's own files (the index changes when git status refreshes it)
        if p.is_symlink():
            out[str(rel)] = "-> " + os.readlink(p)
        elif p.is_file():
            out[str(rel)] = (oct(p.stat().st_mode), p.read_bytes())
    return out


def untracked(checkout: Path) -> str:
    return git("status", "--porcelain", "--untracked-files=all", cwd=checkout).stdout


def test_install_is_complete_idempotent_and_uninstall_undoes_it(fake_home):
    cfg = fake_home / "printer_data" / "config"
    before = snapshot(fake_home)
    res = run("install", fake_home)
    assert res.returncode == 0, res.stderr + res.stdout
    comp = fake_home / "moonraker-site" / "moonraker" / "components" / "clp_klipper.py"
    assert comp.is_symlink() and Path(os.readlink(comp)) == REPO / "install" / "moonraker" / "clp_klipper.py"
    assert (cfg / "clp.cfg").is_symlink() and Path(os.readlink(cfg / "clp.cfg")) == REPO / "macros" / "clp.cfg"
    assert (cfg / "clp_camera.yaml").is_file()
    # The Klipper extra is linked into the checkout's extras, and git does not see it.
    klipper = fake_home / "klipper"
    extra = klipper / "klippy" / "extras" / "clp_hold.py"
    assert extra.is_symlink() and Path(os.readlink(extra)) == EXTRA
    exclude = (klipper / ".git" / "info" / "exclude").read_text()
    assert exclude.splitlines().count(EXCLUDE_LINE) == 1 and exclude.startswith(before["klipper/.git/info/exclude"][1].decode())
    assert untracked(klipper) == ""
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
    assert untracked(klipper) == ""

    out = run("uninstall", fake_home, "--no-pip")
    assert out.returncode == 0, out.stderr
    assert not comp.exists() and not (cfg / "clp.cfg").exists() and not extra.exists()
    assert (cfg / "printer.cfg").read_text() == PRINTER_CFG
    assert (cfg / "moonraker.conf").read_text() == MOONRAKER_CONF
    after = {k: v for k, v in snapshot(fake_home).items() if ".clp-backup-" not in k and not k.endswith("clp_camera.yaml")}
    assert after == before  # byte for byte, .git/info/exclude included
    assert untracked(klipper) == ""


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


def test_klipper_wrong_folder_gets_a_clear_error_before_anything_changes(fake_home, tmp_path):
    before = snapshot(fake_home)
    res = run("install", fake_home, "--no-pip", "--klipper", str(tmp_path / "nowhere"))
    assert res.returncode == 1 and "no klippy/extras folder" in res.stderr and "pass --klipper" in res.stderr
    # The klippy package itself instead of the folder that holds it: the error names the parent.
    klippy = fake_home / "klipper" / "klippy"
    res = run("install", fake_home, "--no-pip", "--klipper", str(klippy))
    assert res.returncode == 1 and f"pass its parent folder, {klippy.parent}" in res.stderr
    assert snapshot(fake_home) == before


def test_klippy_installed_with_pip_site_packages(fake_home):
    """A pip-installed Klippy (the real one from PyPI, .stack/klippy): --klipper is the
    site-packages folder that holds the `klippy` package; there is no git exclude to keep."""
    real = next(KLIPPY_VENV.glob("lib/python3*/site-packages/klippy/extras/__init__.py"), None)
    if real is None:
        msg = "the Klippy environment is missing: `./run test` makes it"
        pytest.fail(msg) if os.environ.get("CI") else pytest.skip(msg)
    site = fake_home / "klippy-site"
    # (without a clp_hold.py the stack itself may have linked there)
    shutil.copytree(real.parent.parent, site / "klippy", ignore=shutil.ignore_patterns("__pycache__", "clp_hold.py"))
    before = snapshot(fake_home)
    res = run("install", fake_home, "--no-pip", "--klipper", str(site))
    assert res.returncode == 0, res.stderr + res.stdout
    extra = site / "klippy" / "extras" / "clp_hold.py"
    assert extra.is_symlink() and Path(os.readlink(extra)) == EXTRA
    assert not (fake_home / "klipper" / "klippy" / "extras" / "clp_hold.py").exists()
    assert "exclude" not in res.stdout
    res = run("uninstall", fake_home, "--no-pip", "--klipper", str(site))
    assert res.returncode == 0, res.stderr
    after = {k: v for k, v in snapshot(fake_home).items() if ".clp-backup-" not in k and not k.endswith("clp_camera.yaml")}
    assert after == before


def test_git_exclude_keeps_the_users_lines_and_bytes(fake_home):
    exclude = fake_home / "klipper" / ".git" / "info" / "exclude"
    mine = b"# mine\r\n*.swp\r\nout"  # CRLF, and no line end after the last line
    exclude.write_bytes(mine)
    assert run("install", fake_home, "--no-pip").returncode == 0
    assert exclude.read_bytes() == mine + b"\r\n" + EXCLUDE_LINE.encode()
    assert run("install", fake_home, "--no-pip").returncode == 0
    assert exclude.read_bytes().count(EXCLUDE_LINE.encode()) == 1
    assert run("uninstall", fake_home, "--no-pip").returncode == 0
    assert exclude.read_bytes() == mine
    # A checkout without .git/info (some clones): it is made, with just our line.
    shutil.rmtree(exclude.parent)
    assert run("install", fake_home, "--no-pip").returncode == 0
    assert exclude.read_text() == EXCLUDE_LINE + "\n"
    assert untracked(fake_home / "klipper") == ""


def test_uninstall_leaves_a_link_that_is_not_ours(fake_home, tmp_path):
    assert run("install", fake_home, "--no-pip").returncode == 0
    extra = fake_home / "klipper" / "klippy" / "extras" / "clp_hold.py"
    other = tmp_path / "someone-elses.py"
    other.write_text("")
    extra.unlink()
    extra.symlink_to(other)
    assert run("uninstall", fake_home, "--no-pip").returncode == 0
    assert extra.is_symlink() and Path(os.readlink(extra)) == other
    # and a regular file there is never replaced
    extra.unlink()
    extra.write_text("# a copy\n")
    res = run("install", fake_home, "--no-pip")
    assert res.returncode == 1 and "is not clp-klipper's link" in res.stderr
    assert extra.read_text() == "# a copy\n"


def klipper_sections(text: str) -> configparser.RawConfigParser:
    """Parsed the way Klippy's configfile parses (RawConfigParser, inline ; and # comments)."""
    parser = configparser.RawConfigParser(strict=False, inline_comment_prefixes=(";", "#"))
    parser.read_string(text)
    return parser


def test_symlinked_configs_are_edited_through_the_link(fake_home):
    cfg = fake_home / "printer_data" / "config"
    mine = fake_home / "my-printer-configs"  # e.g. a git repository of the user's configs
    mine.mkdir()
    for name, text in (("printer.cfg", PRINTER_CFG), ("moonraker.conf", MOONRAKER_CONF)):
        (mine / name).write_text(text)
        (mine / name).chmod(0o640)
        (cfg / name).unlink()
        (cfg / name).symlink_to(mine / name)
    before = snapshot(fake_home)
    res = run("install", fake_home, "--no-pip")
    assert res.returncode == 0, res.stderr + res.stdout
    for name in ("printer.cfg", "moonraker.conf"):
        assert (cfg / name).is_symlink() and Path(os.readlink(cfg / name)) == mine / name  # the link stays
        assert oct((mine / name).stat().st_mode & 0o777) == "0o640"
    assert (mine / "printer.cfg").read_text().startswith("# >>> clp-klipper")
    assert "[include clp.cfg]" in (mine / "printer.cfg").read_text()
    assert "[clp_klipper]" in (mine / "moonraker.conf").read_text()
    assert sorted(p.name for p in mine.iterdir()) == ["moonraker.conf", "printer.cfg"]  # no temporary or backup files
    backups = sorted(p.name.split(".clp-backup-")[0] for p in cfg.glob("*.clp-backup-*"))
    assert backups == ["moonraker.conf", "printer.cfg"]  # backups are next to the link, as regular files
    assert (cfg / "printer.cfg").read_text() == (mine / "printer.cfg").read_text()
    installed = snapshot(fake_home)
    assert run("install", fake_home, "--no-pip").returncode == 0
    assert snapshot(fake_home) == installed
    res = run("uninstall", fake_home, "--no-pip")
    assert res.returncode == 0, res.stderr
    after = {k: v for k, v in snapshot(fake_home).items() if ".clp-backup-" not in k and not k.endswith("clp_camera.yaml")}
    assert after == before  # links, bytes and modes


@pytest.mark.parametrize("style", ["crlf", "no-final-newline", "crlf-no-final-newline"])
def test_users_bytes_are_kept(fake_home, style):
    cfg = fake_home / "printer_data" / "config"
    nl = b"\r\n" if style.startswith("crlf") else b"\n"
    originals = {}
    for name, text in (("printer.cfg", PRINTER_CFG), ("moonraker.conf", MOONRAKER_CONF)):
        data = text.encode().replace(b"\n", nl)
        if style.endswith("no-final-newline"):
            data = data.rstrip(b"\r\n")
        data = data.replace(b"# the user's own", "# the user's own (é)".encode("latin-1"))  # not UTF-8
        originals[name] = data
        (cfg / name).write_bytes(data)
    res = run("install", fake_home, "--no-pip")
    assert res.returncode == 0, res.stderr + res.stdout
    printer, conf = (cfg / "printer.cfg").read_bytes(), (cfg / "moonraker.conf").read_bytes()
    assert printer.endswith(originals["printer.cfg"]) and conf.startswith(originals["moonraker.conf"])
    for data in (printer, conf):
        if nl == b"\r\n":
            assert data.count(b"\n") == data.count(b"\r\n")  # every line end is CRLF
        else:
            assert b"\r" not in data
        assert data.endswith(b"\n") == (style == "crlf")  # a final newline only where there was one
    # Both still parse, the user's last option keeps its value, and the new sections are there.
    p = klipper_sections(printer.decode("latin-1"))
    assert p.has_section("include clp.cfg") and p.get("gcode_macro PAUSE", "rename_existing") == "PAUSE_BASE"
    m = klipper_sections(conf.decode("latin-1"))
    assert m.get("update_manager mainsail", "path") == "~/mainsail"
    assert m.get("clp_klipper", "camera") == "webcam:head"
    assert run("install", fake_home, "--no-pip").returncode == 0
    assert (cfg / "printer.cfg").read_bytes() == printer and (cfg / "moonraker.conf").read_bytes() == conf
    assert run("uninstall", fake_home, "--no-pip").returncode == 0
    assert (cfg / "printer.cfg").read_bytes() == originals["printer.cfg"]
    assert (cfg / "moonraker.conf").read_bytes() == originals["moonraker.conf"]


def test_klipper_as_a_linked_git_worktree(fake_home):
    """~/klipper can be a linked worktree (its .git is a file): the line goes where git reads it."""
    main = fake_home / "klipper"
    wt = fake_home / "klipper-wt"
    git("worktree", "add", "-q", str(wt), cwd=main)
    assert (wt / ".git").is_file()
    exclude = main / ".git" / "info" / "exclude"
    before = exclude.read_bytes()
    res = run("install", fake_home, "--no-pip", "--klipper", str(wt))
    assert res.returncode == 0, res.stderr + res.stdout
    assert (wt / "klippy" / "extras" / "clp_hold.py").is_symlink()
    assert exclude.read_text().splitlines()[-1] == EXCLUDE_LINE and untracked(wt) == ""
    assert run("uninstall", fake_home, "--no-pip", "--klipper", str(wt)).returncode == 0
    assert exclude.read_bytes() == before and not (wt / "klippy" / "extras" / "clp_hold.py").exists()
