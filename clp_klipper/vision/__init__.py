"""clp_klipper.vision"""
