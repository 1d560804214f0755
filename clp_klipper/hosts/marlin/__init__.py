"""Marlin fallback: a pyserial host for a stock Prusa MK3S (or any Marlin-family firmware).

    protocol.py  MarlinLink: numbered, checksummed lines, ok flow control, resends, probes
    host.py      Streamer: a file layer by layer (flat memory), pause / resume / stop sequences
    printer.py   MarlinPrinter: the controller's Printer port over a MarlinLink
    fakefw.py    FakeFirmware: a Marlin-like firmware behind a real pty (tests, benchmarks)
"""
