#!/usr/bin/env bash
# Fresh-machine set-up and the test suite (the README's test command).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/install.sh
.venv/bin/python -m pytest -q
