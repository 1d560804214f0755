"""clp_klipper.hosts"""
