#!/usr/bin/env bash
# Fresh-machine set-up: the system library Open3D needs, a virtual environment in .venv, the
# CPU build of torch and the package with its pinned dependencies and the test and viewer extras.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! ldconfig -p | grep -q libusb-1.0; then
  apt-get update -qq && apt-get install -y -qq libusb-1.0-0
fi
[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/pip install -q torch==2.13.0
.venv/bin/pip install -q -e ".[test,viewer]"
