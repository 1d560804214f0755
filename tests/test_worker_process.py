"""The component's image worker, a child process (hosts/moonraker/pool.py, child.py),
without Klipper: the component's own process stays free of numpy and OpenCV, and
the pool starts, watches and replaces a real worker process."""
from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import textwrap

import pytest

from clp_klipper.hosts.moonraker.options import Options
from clp_klipper.hosts.moonraker.pool import WorkerLost, WorkerPool


def test_component_process_imports_neither_numpy_nor_cv2():
    """Moonraker's process loads the component (and the agent's wrapper), reads its options,
    and holds the worker pool: none of it imports numpy or cv2 (each costs ~15 MB there)."""
    code = textwrap.dedent("""
        import sys
        import clp_klipper.hosts.moonraker.component as c
        import clp_klipper.hosts.moonraker.images, clp_klipper.hosts.moonraker.upload
        import clp_klipper.hosts.moonraker.rejoin, clp_klipper.hosts.agent
        from clp_klipper.hosts.moonraker.options import read_options

        class Cfg:
            error = ValueError
            def __init__(self, d): self.d = d
            def get(self, k, default=None): return self.d.get(k, default)
            def getint(self, k, default=None, minval=None, maxval=None): return int(self.d.get(k, default)) if self.d.get(k, default) is not None else None
            def getfloat(self, k, default=None, minval=None, maxval=None): return float(self.d.get(k, default)) if self.d.get(k, default) is not None else None
            def getboolean(self, k, default=None): return bool(self.d.get(k, default))

        o = read_options(Cfg({"camera": "sim", "profile": "paper"}), "/tmp")
        o.to_dict()
        print(sorted(m for m in ("numpy", "cv2", "clp_klipper.vision.detect", "clp_klipper.gcode.index")
                     if m in sys.modules))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


async def _no_port(hold, op, args):
    raise AssertionError("no printer calls here")


def _opts(**kw) -> Options:
    o = Options(camera="sim")
    for k, v in kw.items():
        setattr(o, k, v)
    return o


def test_pool_replaces_a_killed_worker_and_says_why(tmp_path):
    async def go():
        pool = WorkerPool(_opts(), _no_port, ping_limit=3.0)
        try:
            info = await pool.call("ping")
            w1 = pool.current
            assert info["pid"] == w1.pid != os.getpid()
            gcode = tmp_path / "x.gcode"
            gcode.write_text("G28\nG1 Z0.2 F600\n;LAYER_CHANGE\n;Z:0.2\nG1 X10 Y10 E1 F1200\n")
            task = asyncio.ensure_future(pool.call("prepare", deadline=30.0, path=str(gcode), bed=None))
            os.kill(w1.pid, signal.SIGKILL)
            with pytest.raises(WorkerLost, match=r"was killed \(SIGKILL\)"):
                await task
            info2 = await pool.call("ping")
            assert pool.current is not w1 and info2["pid"] != w1.pid and pool.starts == 2
            assert pool.losses and "SIGKILL" in pool.losses[-1]["why"]
        finally:
            await pool.stop()

    asyncio.run(go())


def test_pool_kills_a_worker_over_its_memory_limit(tmp_path, monkeypatch):
    """The resident-size watch: a worker that grows past worker_memory_mb is ended."""
    async def go():
        pool = WorkerPool(_opts(worker_memory_mb=256), _no_port, ping_limit=5.0)
        try:
            await pool.call("ping")
            w = pool.current
            # a worker-side allocation of ~1 GB, touched page by page, as a runaway would
            hog = asyncio.ensure_future(pool._watched(w, "fault", {"mode": "memory"}, 30.0))
            with pytest.raises(WorkerLost, match="memory limit"):
                await hog
        finally:
            await pool.stop()

    monkeypatch.setenv("CLP_WORKER_FAULTS", "0=memory")
    asyncio.run(go())


def test_detection_settings_are_checked_by_the_worker():
    """The detection settings need the vision core: the worker checks them when it starts, and
    refuses (the component's calls fail with why; no worker is left behind)."""
    async def go():
        pool = WorkerPool(_opts(policy_extra={"detect": {"no_such_setting": 1}}), _no_port, ping_limit=3.0)
        try:
            with pytest.raises(WorkerLost, match=r"refused the \[clp_klipper\] options: .*no_such_setting"):
                await pool.call("ping")
            assert pool.current is None
        finally:
            await pool.stop()

    asyncio.run(go())


def test_local_ironing_options_reach_the_policy_with_the_policy_bounds():
    """[clp_klipper] local_margin_mm / local_hop_mm go to the policy, bounded by its own table."""
    from clp_klipper.control.policy import limits
    from clp_klipper.hosts.moonraker.options import read_options

    seen = {}

    class Cfg:
        error = ValueError

        def __init__(self, d):
            self.d = d

        def get(self, k, default=None):
            return self.d.get(k, default)

        def getint(self, k, default=None, minval=None, maxval=None):
            return int(self.d[k]) if k in self.d else default

        def getfloat(self, k, default=None, minval=None, maxval=None):
            seen[k] = (minval, maxval)
            if k not in self.d:
                return default
            v = float(self.d[k])
            if (minval is not None and v < minval) or (maxval is not None and v > maxval):
                raise self.error(f"{k} out of range")
            return v

        def getboolean(self, k, default=None):
            return bool(self.d.get(k, default))

    o = read_options(Cfg({"camera": "sim", "local_hop_mm": "0.8", "local_margin_mm": "2"}), "/tmp")
    pol = Options.from_dict(o.to_dict()).policy()           # as the image worker rebuilds it
    assert pol.local_hop_mm == 0.8 and pol.local_margin_mm == 2.0
    assert seen["local_hop_mm"] == limits("local_hop_mm")[1:]
    assert read_options(Cfg({"camera": "sim"}), "/tmp").policy().local_hop_mm == 0.4
    with pytest.raises(ValueError):
        read_options(Cfg({"camera": "sim", "local_hop_mm": "9"}), "/tmp")
