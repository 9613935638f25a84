#!/usr/bin/env bash
# Sets up (scripts/setup.sh) and runs the demo: `uwb-ibe demo --out demo-out`.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/uwb-ibe demo --out "${1:-demo-out}"
