#!/usr/bin/env python3
"""Install or uninstall clp-klipper on a Klipper host (printer_data layout).

Called by install.sh / uninstall.sh; standard library only, so it runs with the
host's own python3. Every config file it edits is backed up first (FILE.clp-backup-<time>),
every block it adds is fenced by marker comments, and a second run changes nothing.
A config file that is a symlink is edited through the link (its target gets the block),
and everything but the block keeps the user's bytes: line ends (LF or CRLF), a missing
final newline, any encoding, so uninstall gives back the very same file.
"""
from __future__ import annotations

import argparse
import contextlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
BEGIN = "# >>> clp-klipper (added by install.sh; uninstall.sh removes this block)"
END = "# <<< clp-klipper"
COMPONENT_SHIM = REPO / "install" / "moonraker" / "clp_klipper.py"
MACROS = REPO / "macros" / "clp.cfg"
EXTRA_NAME = "klippy/extras/clp_hold.py"  # the same path in this repository and in Klipper's
EXTRA = REPO / EXTRA_NAME
CAMERA_EXAMPLE = REPO / "config" / "camera.example.yaml"
REQUIREMENTS = "install/requirements-moonraker.txt"


class InstallError(Exception):
    pass


def say(msg: str) -> None:
    print(f"clp-klipper: {msg}")


def parse_args(argv: list[str]) -> argparse.Namespace:
    home = Path.home()
    p = argparse.ArgumentParser(prog="install.sh", description="Install clp-klipper into a Klipper/Moonraker host.")
    p.add_argument("action", choices=["install", "uninstall"])
    p.add_argument("--printer-data", type=Path, metavar="DIR", default=home / "printer_data",
                   help="the printer_data folder (default ~/printer_data)")
    p.add_argument("--moonraker", type=Path, metavar="DIR", default=home / "moonraker",
                   help="the folder that holds the `moonraker` package: a git checkout or a virtual "
                        "environment's site-packages (default ~/moonraker)")
    p.add_argument("--klipper", type=Path, metavar="DIR", default=home / "klipper",
                   help="the folder that holds `klippy/extras/`: a git checkout or a virtual "
                        "environment's site-packages (default ~/klipper)")
    p.add_argument("--moonraker-venv", type=Path, metavar="DIR", default=home / "moonraker-env",
                   help="Moonraker's virtual environment (default ~/moonraker-env)")
    p.add_argument("--restart", action="store_true", help="restart Klipper and Moonraker when done")
    p.add_argument("--no-pip", action="store_true", help="do not install the Python package (it is already in Moonraker's environment)")
    return p.parse_args(argv)


def components_dir(moonraker: Path) -> Path:
    for cand in (moonraker / "moonraker" / "components", moonraker / "components"):
        if (cand / "__init__.py").exists() or cand.is_dir() and (cand.parent / "server.py").exists():
            return cand
    raise InstallError(f"no Moonraker components folder under {moonraker}: pass --moonraker with the folder "
                       "that holds the `moonraker` package (a git checkout like ~/moonraker, or a venv's site-packages)")


def extras_dir(klipper: Path) -> Path:
    cand = klipper / "klippy" / "extras"
    if (cand / "__init__.py").is_file():
        return cand
    hint = ""
    if (klipper / "extras" / "__init__.py").is_file():
        hint = f" ({klipper} is the klippy package itself: pass its parent folder, {klipper.parent})"
    raise InstallError(f"no klippy/extras folder under {klipper}{hint}: pass --klipper with the folder that holds "
                       "klippy/extras/ (a git checkout like ~/klipper, or the site-packages of Klippy's virtual environment)")


def git_exclude_file(klipper: Path) -> Path | None:
    """The exclude file of the git checkout at `klipper`, or None when it is not a checkout."""
    dot = klipper / ".git"
    if dot.is_dir():
        return dot / "info" / "exclude"
    if dot.is_file():  # a linked worktree or a submodule: git knows where its exclude file is
        try:
            res = subprocess.run(["git", "-C", str(klipper), "rev-parse", "--git-path", "info/exclude"],
                                 capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.TimeoutExpired):
            return None
        if res.returncode == 0 and res.stdout.strip():
            return klipper / res.stdout.strip()  # an absolute path stays as it is
    return None


def read_text(path: Path) -> str:
    """The file as it is: no newline translation, bytes that are not UTF-8 kept as they are."""
    with open(path, encoding="utf-8", errors="surrogateescape", newline="") as f:
        return f.read()


def line_end(text: str) -> str:
    """The file's line end (its first one), LF for a file with none."""
    m = re.search(r"\r?\n", text)
    return m.group(0) if m else "\n"


def backup(path: Path) -> Path:
    dest = path.with_name(f"{path.name}.clp-backup-{time.strftime('%Y%m%d-%H%M%S')}")
    n = 1
    while dest.exists():
        dest = path.with_name(f"{path.name}.clp-backup-{time.strftime('%Y%m%d-%H%M%S')}-{n}")
        n += 1
    shutil.copy2(path, dest)
    return dest


def write_atomic(path: Path, text: str) -> Path:
    """Replace the file's contents at once. A symlink stays a symlink: the file it points to
    is written, by a temporary file in that file's folder, with that file's mode (and owner,
    when run as root)."""
    target = path.resolve()
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".clp-tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", errors="surrogateescape", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        if target.exists():
            st = target.stat()
            os.chmod(tmp, st.st_mode & 0o7777)
            if os.geteuid() == 0:
                os.chown(tmp, st.st_uid, st.st_gid)
        else:
            mask = os.umask(0)
            os.umask(mask)
            os.chmod(tmp, 0o666 & ~mask)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return target


def has_section(text: str, name: str) -> bool:
    return re.search(rf"^\[\s*{re.escape(name)}\s*\]", text, re.M | re.I) is not None


def has_include(text: str, name: str) -> bool:
    return re.search(rf"^\[\s*include\s+{re.escape(name)}\s*\]", text, re.M) is not None


def with_block(text: str, block: str, at_top: bool = False) -> str:
    """`text` with the fenced block added, in the file's own line ends: at the top with a blank
    line after it, or at the end with a blank line before it. A file whose last line has no
    line end gets one there (so the block starts on a line of its own) and still ends without."""
    nl = line_end(text)
    fenced = nl.join([BEGIN, *block.strip("\n").split("\n"), END])
    if at_top:
        return fenced + nl + nl + text
    if not text or text.endswith("\n"):
        return text + nl + fenced + nl
    return text + nl + nl + fenced


BLOCK_RE = re.compile(rf"^{re.escape(BEGIN)}\r?\n.*?^{re.escape(END)}(\r?\n|\Z)", re.S | re.M)


def _drop_line_end(text: str, at_end: bool) -> str:
    m = re.search(r"\r?\n\Z", text) if at_end else re.match(r"\r?\n", text)
    if not m:
        return text
    return text[:m.start()] if at_end else text[m.end():]


def without_blocks(text: str) -> str:
    """Undo with_block exactly: each fenced block, with the blank line it came with and, for a
    block that ends the file without a line end, the line end added before it."""
    while True:
        m = BLOCK_RE.search(text)
        if m is None:
            return text
        head, tail = text[:m.start()], text[m.end():]
        if not head:
            tail = _drop_line_end(tail, at_end=False)
        else:
            if re.search(r"(?:\A|\n)\r?\n\Z", head):  # the blank line before the block
                head = _drop_line_end(head, at_end=True)
            if not m.group(1) and not tail:
                head = _drop_line_end(head, at_end=True)
        text = head + tail


def add_block(path: Path, block: str, at_top: bool = False) -> bool:
    new = with_block(read_text(path), block, at_top)
    saved = backup(path)
    target = write_atomic(path, new)
    say(f"edited {path}{'' if target == path else f' (the file it links to, {target})'} (backup {saved.name})")
    return True


def remove_blocks(path: Path) -> bool:
    if not path.exists():
        return False
    text = read_text(path)
    new = without_blocks(text)
    if new == text:
        return False
    saved = backup(path)
    target = write_atomic(path, new)
    say(f"removed clp-klipper's sections from {path}{'' if target == path else f' ({target})'} (backup {saved.name})")
    return True


def add_exclude(exclude: Path) -> bool:
    """Add the extra's path to a git exclude file once, keeping its other lines as they are."""
    text = read_text(exclude) if exclude.exists() else ""
    if EXTRA_NAME in text.splitlines():
        return False
    nl = line_end(text)
    if not text or text.endswith("\n"):
        new = text + EXTRA_NAME + nl
    else:  # no line end after the last line: add one before ours, and none after it
        new = text + nl + EXTRA_NAME
    exclude.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(exclude, new)
    say(f"added {EXTRA_NAME} to {exclude}")
    return True


def remove_exclude(exclude: Path) -> bool:
    if not exclude.exists():
        return False
    text = read_text(exclude)
    lines = text.splitlines(keepends=True)
    keep = [l for l in lines if l.rstrip("\r\n") != EXTRA_NAME]
    if len(keep) == len(lines):
        return False
    if lines[-1] == EXTRA_NAME and keep:
        keep[-1] = keep[-1].rstrip("\r\n")  # ours was the last line, without a line end: so was the one before
    write_atomic(exclude, "".join(keep))
    say(f"removed {EXTRA_NAME} from {exclude}")
    return True


def link(src: Path, dest: Path) -> bool:
    if dest.is_symlink() and Path(os.readlink(dest)) == src:
        return False
    if dest.exists() or dest.is_symlink():
        if dest.is_symlink():
            dest.unlink()
        else:
            raise InstallError(f"{dest} exists and is not clp-klipper's link: move it away and run again")
    dest.symlink_to(src)
    say(f"linked {dest} -> {src}")
    return True


def unlink(src: Path, dest: Path) -> bool:
    if dest.is_symlink() and Path(os.readlink(dest)) == src:
        dest.unlink()
        say(f"removed link {dest}")
        return True
    return False


def git_origin() -> str:
    try:
        out = subprocess.run(["git", "-C", str(REPO), "remote", "get-url", "origin"], capture_output=True, text=True, timeout=10)
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip()
    except (OSError, subprocess.TimeoutExpired):
        pass
    return str(REPO)


def moonraker_sections(args: argparse.Namespace) -> str:
    # Only what the user must choose; every other option keeps the component's own default
    # (one source of truth: the component reads its defaults, docs/klipper.md lists them).
    cal = args.printer_data / "config" / "clp_camera.yaml"
    return "\n".join([
        "[clp_klipper]",
        "camera: webcam:head",
        f"calibration: {cal}",
        "",
        "[update_manager clp_klipper]",
        "type: git_repo",
        f"path: {REPO}",
        f"origin: {git_origin()}",
        "primary_branch: main",
        f"virtualenv: {args.moonraker_venv}",
        f"requirements: {REQUIREMENTS}",
        "is_system_service: False",
        "managed_services: moonraker klipper",
    ])


def pip_install(venv: Path, uninstall: bool = False) -> None:
    pip = venv / "bin" / "pip"
    if not pip.exists():
        raise InstallError(f"no pip in {venv}: pass --moonraker-venv with Moonraker's virtual environment")
    if uninstall:
        cmd = [str(pip), "uninstall", "-y", "clp-klipper"]
    else:
        # Keep what Moonraker pinned (pyserial 3.4): constrain to the versions already installed.
        frozen = subprocess.run([str(pip), "freeze", "--exclude-editable"], capture_output=True, text=True, check=True).stdout
        pins = "".join(l + "\n" for l in frozen.splitlines() if "==" in l and not l.startswith("clp-klipper"))
        with tempfile.NamedTemporaryFile("w", suffix="-constraints.txt", delete=False) as cons:
            cons.write(pins)
        cmd = [str(pip), "install", "-q", "--disable-pip-version-check", "-c", cons.name, "-e", str(REPO)]
    say(" ".join(cmd))
    try:
        res = subprocess.run(cmd)
    finally:
        if not uninstall:
            os.unlink(cons.name)
    if res.returncode != 0 and not uninstall:
        raise InstallError(f"pip failed in {venv} (exit {res.returncode}); the output above says why")


def package_installed(venv: Path) -> bool:
    py = venv / "bin" / "python"
    # -I and cwd=/ so a checkout in the current folder is not mistaken for an install.
    res = subprocess.run([str(py), "-I", "-c", "import clp_klipper, cv2, sys; sys.stdout.write(clp_klipper.__file__)"],
                         capture_output=True, text=True, cwd="/")
    return res.returncode == 0 and res.stdout.startswith(str(REPO))


def restart() -> None:
    for svc in ("klipper", "moonraker"):
        cmd = ["systemctl", "restart", svc]
        if os.geteuid() != 0:
            cmd.insert(0, "sudo")
        say(" ".join(cmd))
        subprocess.run(cmd)


def install(args: argparse.Namespace) -> int:
    cfg = args.printer_data / "config"
    printer_cfg, moonraker_conf = cfg / "printer.cfg", cfg / "moonraker.conf"
    for f in (printer_cfg, moonraker_conf):
        if not f.exists():
            raise InstallError(f"{f} not found: pass --printer-data with your printer_data folder")
    comps = components_dir(args.moonraker)
    extras = extras_dir(args.klipper)
    changed = False
    if not args.no_pip and not package_installed(args.moonraker_venv):
        pip_install(args.moonraker_venv)
        changed = True
    changed |= link(COMPONENT_SHIM, comps / "clp_klipper.py")
    changed |= link(EXTRA, extras / "clp_hold.py")
    exclude = git_exclude_file(args.klipper)
    if exclude is not None:
        changed |= add_exclude(exclude)
    changed |= link(MACROS, cfg / "clp.cfg")
    cal = cfg / "clp_camera.yaml"
    if not cal.exists():
        shutil.copy2(CAMERA_EXAMPLE, cal)
        say(f"wrote {cal} (the example camera: run `clp calibrate` for yours)")
        changed = True
    if not has_include(read_text(printer_cfg), "clp.cfg"):
        changed |= add_block(printer_cfg, "[include clp.cfg]", at_top=True)
    conf_text = read_text(moonraker_conf)
    if has_section(conf_text, "clp_klipper") or has_section(conf_text, "update_manager clp_klipper"):
        say(f"{moonraker_conf} already has clp-klipper's sections: left as they are")
    else:
        changed |= add_block(moonraker_conf, moonraker_sections(args))
    say("installed" if changed else "already installed: nothing changed")
    if args.restart:
        restart()
    elif changed:
        say("restart Klipper and Moonraker to load it (or run again with --restart)")
    return 0


WEBCAM_UID_PREFIX = "ffffffff-ffff-ffff-ffff-"   # the uid of clp's webcam entry (hosts/moonraker/webcam.py)


def moonraker_address(conf: Path) -> tuple[str, int]:
    """Where Moonraker listens, from its [server] section (its defaults otherwise)."""
    host, port = "127.0.0.1", 7125
    try:
        text = read_text(conf)
    except OSError:
        return host, port
    m = re.search(r"^\[server\][^\n]*\n(.*?)(?=^\[|\Z)", text, re.M | re.S)
    body = m.group(1) if m else ""
    pm = re.search(r"^port\s*[:=]\s*(\d+)", body, re.M)
    hm = re.search(r"^host\s*[:=]\s*(\S+)", body, re.M)
    if pm:
        port = int(pm.group(1))
    if hm and hm.group(1) not in ("0.0.0.0", "all", "::"):
        host = hm.group(1)
    return host, port


def remove_webcam(printer_data: Path) -> bool:
    """clp's entry out of Moonraker's webcam list: through the running Moonraker (it updates its
    list and the UIs at once), else from its database file (Moonraker stopped, or refusing us)."""
    import json
    import urllib.error
    import urllib.parse
    import urllib.request

    host, port = moonraker_address(printer_data / "config" / "moonraker.conf")
    base = f"http://{host}:{port}"
    refused = False
    try:
        with urllib.request.urlopen(f"{base}/server/webcams/list", timeout=3) as resp:
            cams = json.load(resp)["result"]["webcams"]
        ours = [c for c in cams if str(c.get("uid", "")).startswith(WEBCAM_UID_PREFIX)]
        for cam in ours:
            req = urllib.request.Request(f"{base}/server/webcams/item?" + urllib.parse.urlencode({"uid": cam["uid"]}),
                                         method="DELETE")
            urllib.request.urlopen(req, timeout=5).close()
            say(f"removed the webcam entry '{cam.get('name')}' from Moonraker")
        return bool(ours)
    except urllib.error.HTTPError as exc:
        refused = True
        say(f"Moonraker refused to remove the clp webcam entry ({exc.code}): removing it from its database file")
    except (OSError, ValueError, KeyError):
        pass                # Moonraker is not running here: its database file then
    db = printer_data / "database" / "moonraker-sql.db"   # Moonraker 0.9+ (SQL_DB_FILENAME)
    if not db.is_file():
        return False
    import sqlite3
    with contextlib.closing(sqlite3.connect(str(db), timeout=10)) as conn, conn:
        n = conn.execute("DELETE FROM namespace_store WHERE namespace = 'webcams' AND key LIKE ?",
                         (WEBCAM_UID_PREFIX + "%",)).rowcount
    if n:
        say("removed the clp webcam entry from Moonraker's database" + (" (restart Moonraker: it lists it until then)" if refused else ""))
    return n > 0


def uninstall(args: argparse.Namespace) -> int:
    cfg = args.printer_data / "config"
    changed = False
    try:
        changed |= remove_webcam(args.printer_data)
    except Exception as exc:  # noqa: BLE001 - the rest of the uninstall goes on
        say(f"could not remove the clp webcam entry ({exc}): delete it in the UI's webcam settings")
    try:
        comps = components_dir(args.moonraker)
        changed |= unlink(COMPONENT_SHIM, comps / "clp_klipper.py")
    except InstallError as exc:
        say(str(exc))
    try:
        changed |= unlink(EXTRA, extras_dir(args.klipper) / "clp_hold.py")
    except InstallError as exc:
        say(str(exc))
    exclude = git_exclude_file(args.klipper)
    if exclude is not None:
        changed |= remove_exclude(exclude)
    changed |= unlink(MACROS, cfg / "clp.cfg")
    changed |= remove_blocks(cfg / "printer.cfg")
    changed |= remove_blocks(cfg / "moonraker.conf")
    if not args.no_pip and (args.moonraker_venv / "bin" / "pip").exists() and package_installed(args.moonraker_venv):
        pip_install(args.moonraker_venv, uninstall=True)
        changed = True
    say("uninstalled (your calibration file and reports are kept)" if changed else "not installed: nothing changed")
    if args.restart:
        restart()
    return 0


def main(argv: list[str]) -> int:
    args = parse_args(argv)
    args.printer_data = args.printer_data.expanduser().resolve()
    args.moonraker = args.moonraker.expanduser().resolve()
    args.klipper = args.klipper.expanduser().resolve()
    args.moonraker_venv = args.moonraker_venv.expanduser().absolute()
    try:
        return install(args) if args.action == "install" else uninstall(args)
    except (InstallError, OSError) as exc:
        print(f"clp-klipper: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
