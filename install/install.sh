#!/usr/bin/env bash
# Install clp-klipper on a Klipper host:
#   install/install.sh [--printer-data DIR] [--klipper DIR] [--moonraker DIR] [--moonraker-venv DIR] [--restart] [--no-pip]
# Defaults: ~/printer_data, ~/klipper, ~/moonraker, ~/moonraker-env. Idempotent; backs up what it edits.
set -euo pipefail
exec python3 "$(dirname "$(readlink -f "${BASH_SOURCE[0]}")")/install.py" install "$@"
