#!/usr/bin/env bash
# Undo install.sh exactly (same options). Keeps your calibration file and reports.
set -euo pipefail
exec python3 "$(dirname "$(readlink -f "${BASH_SOURCE[0]}")")/install.py" uninstall "$@"
