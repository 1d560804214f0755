"""The Moonraker host: the `[clp_klipper]` component (component.py) and its parts."""
