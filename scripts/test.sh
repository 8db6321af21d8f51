#!/usr/bin/env bash
# Fresh-machine set-up and the test suite (the README's test command).
set -euo pipefail
cd "$(dirname "$0")/.."
if ! ldconfig -p | grep -q libusb-1.0; then  # Open3D's import needs the system libusb
  apt-get update -qq && apt-get install -y -qq libusb-1.0-0
fi
python3 -m venv .venv
. .venv/bin/activate
pip install -q torch==2.13.0
pip install -q -e ".[test]"
python -m pytest -q
