"""clp_klipper.cameras"""
