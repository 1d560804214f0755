"""clp_klipper.gcode"""
