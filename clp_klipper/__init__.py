"""clp-klipper: closed-loop, vision-based FDM printing for airtight soft actuators."""

__version__ = "0.1.0"
