"""`clp agent --moonraker ws://HOST:7125/websocket [--api-key KEY]`: the closed loop as a
Moonraker agent (another machine, another environment): the [clp_klipper] component's
own logic over Moonraker's websocket (hosts/agent.py). Reconnects after Moonraker
restarts; the [clp_hold] extra's watchdog ends a hold the agent cannot finish."""
from __future__ import annotations

import asyncio
import logging
import os
import signal
import urllib.parse

from ..errors import ClpError

NAME = "agent"
HELP = "run the closed loop as a Moonraker agent over its websocket (status/enable/report/image as agent methods)"


def add_arguments(p) -> None:
    p.add_argument("--moonraker", required=True, metavar="URL", help="Moonraker's websocket, e.g. ws://printer.local:7125/websocket")
    p.add_argument("--api-key", default=None, help="Moonraker API key (when the agent's address is not a trusted client)")
    p.add_argument("--data", default="~/.local/share/clp-agent", metavar="DIR",
                   help="the agent's folder: downloaded prints, reports, settings (default: %(default)s)")
    p.add_argument("--camera", default=None, help="camera source, as [clp_klipper] camera (default webcam:head)")
    p.add_argument("--calibration", default=None, metavar="FILE", help="camera calibration YAML (clp calibrate)")
    p.add_argument("--option", "-o", action="append", default=[], metavar="KEY=VALUE",
                   help="any other [clp_klipper] option (docs/klipper.md), e.g. -o shadow=true -o sim_preset=poor")
    p.add_argument("--verbose", "-v", action="store_true", help="log every connection event")


def options_from(args) -> dict[str, str]:
    opts: dict[str, str] = {}
    for item in args.option:
        if "=" not in item:
            raise ClpError(f"--option {item!r}: expected KEY=VALUE (e.g. shadow=true)")
        k, v = item.split("=", 1)
        opts[k.strip()] = v.strip()
    for key, val in (("camera", args.camera), ("calibration", args.calibration)):
        if val is not None:
            opts[key] = str(val)
    return opts


def run(args) -> int:
    from ..hosts.agent import Agent

    u = urllib.parse.urlparse(args.moonraker)
    if u.scheme not in ("ws", "wss") or not u.netloc:
        raise ClpError(f"--moonraker {args.moonraker!r}: expected ws://HOST:PORT/websocket")
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(message)s")
    agent = Agent(args.moonraker, options_from(args), os.path.expanduser(args.data), api_key=args.api_key)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, stop.set)
            except (NotImplementedError, RuntimeError):
                pass
        agent.build()            # options checked before anything connects
        print(f"clp agent: serving {args.moonraker} (Ctrl-C stops)", flush=True)
        await agent.run(stop)

    asyncio.run(main())
    return 0
