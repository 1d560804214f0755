"""clp_klipper.control"""
