#!/usr/bin/env bash
# The whole test suite: unit + live tests natively, then the systemd scenario tests under a real systemd
# in systemd-nspawn (tools/systemd_harness.sh), then the vcan tests inside the QEMU harness.
#
# Every test but the browser ones must pass the first time. The process-pair tests (marker `live`,
# tests/conftest.py) run real controller/plant pairs on whatever machine this is: their functional checks
# in lockstep (paced by command, no deadline: docs/lockstep.md), the few at a real rate asserting only what
# the logic guarantees (every miss counted, a safe stop with its reason), so a busy host cannot fail them
# and they get no rerun. The browser tests (marker `browser`: the Rerun web viewer in headless Chromium on
# a software rasterizer) judge what a page draws within minutes, which a starved 2-vCPU host can delay past
# any budget: the failed ones of that stage alone are run once more (every rerun is printed).
#
# Nothing may hang CI: every test has a timeout (pytest-timeout, pyproject.toml: 300 s unless marked), and
# each stage runs under `timeout` as well (STAGE_LIMIT_S), so a stuck stage fails the run in minutes with
# every thread's stack printed rather than at CI's 90-minute limit.
set -uo pipefail
cd "$(dirname "$0")/.."
export RERUN_ANALYTICS=0
STAGE_LIMIT_S=${STAGE_LIMIT_S:-1200}
lim() { timeout --kill-after=30 "$STAGE_LIMIT_S" "$@"; }
# pytest: exit 5 means "nothing collected" (e.g. a path given with no test of that stage): not a failure
pt() { lim .venv/bin/python -m pytest "$@"; local rc=$?; [ "$rc" -eq 5 ] && rc=0; return "$rc"; }
# the unit stage on pytest-xdist workers: one a CPU (TEST_WORKERS to change it), each test file on one worker
# (--dist loadfile: a module's fixtures are made once, its tests keep their order). The unit tests share no
# state (each its own tmp_path, free ports, kernel caches under tmp_path) and none runs the pair at a real rate.
WORKERS=${TEST_WORKERS:-auto}
pt -q -n "$WORKERS" --dist loadfile -m "not vcan and not systemd and not live and not browser" "$@" || exit $?
# the live stage one test at a time, nothing beside it (some pairs run at a real rate: docs/ci.md)
pt -q -m "live and not vcan and not systemd" "$@" || exit $?
if ! pt -q -m "browser and not vcan and not systemd" "$@"; then
  echo "=== rerunning the failed browser tests once ==="
  pt -q -m "browser and not vcan and not systemd" --last-failed --last-failed-no-failures none "$@" || exit $?
fi
# systemd tests: one booted container for all scenarios (~2 min); skipped where the harness cannot run
# (not root, no systemd-nspawn): it says why
if bash tools/systemd_harness.sh --check; then
  if ! lim bash tools/systemd_harness.sh pytest -q -rP -m systemd tests/test_systemd_services.py; then
    echo "=== rerunning the failed systemd tests once (a fresh container) ==="
    lim bash tools/systemd_harness.sh pytest -q -rP -m systemd tests/test_systemd_services.py --last-failed \
      --last-failed-no-failures none || exit $?
  fi
else
  echo "systemd tests skipped: tools/systemd_harness.sh cannot run on this machine"
fi
# vcan tests: natively where vcan0 exists, else inside a stock kernel under QEMU (tools/vcan_harness.sh).
# Only the files that mark tests `pytest.mark.vcan` are handed over: the guest runs ~30x slower, and
# collecting all of tests/ there (importing every test module) took minutes for the 3 tests of test_vcan.py.
vcan_files=$(grep -l 'mark\.vcan' tests/test_*.py)
if [ -z "$vcan_files" ]; then
  echo "no vcan tests (no file marks pytest.mark.vcan)"; exit 0
elif ip link show vcan0 >/dev/null 2>&1; then
  # shellcheck disable=SC2086
  lim .venv/bin/python -m pytest -q -m vcan $vcan_files
else
  # shellcheck disable=SC2086
  lim bash tools/vcan_harness.sh pytest -q -p no:xdist -m vcan $vcan_files
fi
rc=$?
[ "$rc" -eq 5 ] && { echo "no vcan tests collected"; rc=0; }
exit $rc
