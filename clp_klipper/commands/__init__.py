"""Subcommands of `clp`; see clp_klipper.cli for the contract each module follows."""
