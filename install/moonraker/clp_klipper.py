"""Moonraker imports a component as `moonraker.components.<section>`: this
module, linked into Moonraker's components folder as `clp_klipper.py`, makes
the `[clp_klipper]` section load the component from the installed
clp-klipper package (installed into Moonraker's environment)."""
from clp_klipper.hosts.moonraker.component import load_component  # noqa: F401
