#!/usr/bin/env bash
# Create .venv and install the project with its test extras (idempotent).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/pip install -q --upgrade pip
.venv/bin/pip install -q -e '.[test]'
.venv/bin/rerun analytics disable >/dev/null 2>&1 || true
# compile the plant's physics kernel into its disk cache now, not at the first `grind plant`: one variant per
# set of enabled elements, those of the shipped presets (configs/plants/: ideal, industrial, industrial_harsh)
# and the paper law's arithmetic (controller/law_kernel.py), ahead of time: the controller then needs no numba.
# The two builds are independent (each its own cache folder) and single-threaded: they run side by side.
.venv/bin/python -m plant_emulator.kernel &
plant_build=$!
.venv/bin/python -m controller.law_kernel || true
wait "$plant_build" || true
