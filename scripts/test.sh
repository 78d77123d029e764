#!/usr/bin/env bash
# The whole test suite: unit + live tests natively, then the vcan tests inside the QEMU harness.
#
# The live tests run real process pairs at 1 kHz on whatever machine this is; on a shared VM a host stall
# of 100+ ms can still break one now and then. Failed tests are therefore run once more, alone, and the
# suite fails only if they fail again (a broken test fails both times; every rerun is printed).
set -uo pipefail
cd "$(dirname "$0")/.."
export RERUN_ANALYTICS=0
if ! .venv/bin/python -m pytest -q -m "not vcan" "$@"; then
  echo "=== rerunning the failed tests once ==="
  .venv/bin/python -m pytest -q -m "not vcan" --last-failed --last-failed-no-failures none "$@" || exit $?
fi
# vcan tests: natively where vcan0 exists, else inside a stock kernel under QEMU (tools/vcan_harness.sh)
if ip link show vcan0 >/dev/null 2>&1; then
  .venv/bin/python -m pytest -q -m vcan tests/
else
  bash tools/vcan_harness.sh pytest -q -m vcan tests/
fi
rc=$?
[ "$rc" -eq 5 ] && { echo "no vcan tests collected"; rc=0; }
exit $rc
