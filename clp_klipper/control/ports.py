"""The controller's two ports live in `clp_klipper.ports` (a neutral module: vision, cameras
and hosts use them without importing control); re-exported here for the controller's readers."""
from ..ports import BedLimits, Camera, LayerContext, Printer, PrinterState  # noqa: F401
