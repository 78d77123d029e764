#!/usr/bin/env bash
# The whole test suite: unit + live tests natively, then the vcan tests inside the QEMU harness.
set -uo pipefail
cd "$(dirname "$0")/.."
export RERUN_ANALYTICS=0
.venv/bin/python -m pytest -q -m "not vcan" "$@" || exit $?
# vcan tests: natively where vcan0 exists, else inside a stock kernel under QEMU (tools/vcan_harness.sh)
if ip link show vcan0 >/dev/null 2>&1; then
  .venv/bin/python -m pytest -q -m vcan tests/
else
  bash tools/vcan_harness.sh pytest -q -m vcan tests/
fi
rc=$?
[ "$rc" -eq 5 ] && { echo "no vcan tests collected"; rc=0; }
exit $rc
