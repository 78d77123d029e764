#!/usr/bin/env bash
# Boot a real systemd as PID 1 of a systemd-nspawn container over a throw-away root, install the repo's
# units there unchanged, and run a command against it.
#
# Why: PID 1 of the development/CI machine is not systemd, so `systemd-analyze verify` was all the units
# got. In the container, Type=notify, READY/STATUS/WATCHDOG, Restart=, BindsTo=/Requires=/PartOf= and
# the start limits behave as on a real host (see shared/design/platform-notes.md, "systemd").
#
# How (every step is undone by the EXIT trap, also on a signal or a timeout):
#   - a tmpfs in a fresh /tmp/systemd_harness.* folder holds the overlay's upper and work dirs; an
#     overlay with lowerdir=/ is the container's root, so nothing of the machine's own root changes
#     (`--volatile=overlay` refuses `-D /`, and `--volatile=yes` stops at the first-boot wizard);
#   - into that root: configs/systemd/*.service copied byte for byte to /etc/systemd/system/,
#     /usr/local/bin/grind-plant and grind-controller (what `pip install .` would provide: here small
#     wrappers that exec the venv's console scripts with the repo on PYTHONPATH), and
#     /etc/grind/plant.yaml + controller.yaml (SYSD_CONFIG), and a run key /etc/grind/rig.key (grind keygen;
#     a config uses it with `security: {key_path: /etc/grind/rig.key}`);
#   - systemd-nspawn -b with --register=no --keep-unit (there is no host systemd to register with; it
#     stops at once without them), --private-network (loopback only), --capability=CAP_IPC_LOCK (zenoh's
#     shared-memory segment needs mlock), the repo and the venv bound read-only, booted into
#     basic.target (nothing of the machine's own services starts);
#   - once `systemctl is-system-running --wait` answers, the command runs ON THIS MACHINE with:
#       SYSD_PID      the container's PID 1 as seen from here: run anything inside with
#                     `nsenter -t "$SYSD_PID" -a -- systemctl status grind-plant`
#       SYSD_ROOT     the container's root as seen from here (read /var/lib/grind/... there)
#       SYSD_MACHINE  the container's name;   SYSD_REPO, SYSD_VENV  as bound inside
#
# Usage:
#   tools/systemd_harness.sh <command> [args...]       run the command as described above
#   tools/systemd_harness.sh pytest [pytest args...]   shorthand: the venv's pytest
#   tools/systemd_harness.sh --check                   exit 0 if the harness can run here, else 77
# Examples:
#   tools/systemd_harness.sh pytest -q -m systemd tests/test_systemd_services.py
#   tools/systemd_harness.sh sh -c 'nsenter -t $SYSD_PID -a -- systemctl start grind-plant'
#
# Environment (all optional):
#   SYSD_VENV       virtual environment to bind and run (default: the repo's .venv)
#   SYSD_CONFIG     scenario YAML installed as /etc/grind/plant.yaml and controller.yaml
#                   (default configs/paper_case3_lump_1mm.yaml; tests usually write their own)
#   SYSD_TIMEOUT_S  wall-clock limit for the command (default 600); 124 on expiry
#   SYSD_KEEP_LOG   file to copy the container's console log and journal into at the end
# Exit status: the command's; 124 on timeout; 77 if this machine cannot run the harness (not root, no
# systemd-nspawn / nsenter / systemd, no overlayfs); 125 if the container did not boot; 2 on usage errors.
#
# Apt packages: systemd, systemd-container (systemd-nspawn), util-linux (nsenter). Tested with systemd 252.
set -u

REPO_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${SYSD_VENV:-$REPO_ROOT/.venv}"
TIMEOUT_S="${SYSD_TIMEOUT_S:-600}"
CONFIG="${SYSD_CONFIG:-$REPO_ROOT/configs/paper_case3_lump_1mm.yaml}"
SYSTEMD_BIN=/lib/systemd/systemd
BOOT_TIMEOUT_S=60

log() { echo "systemd_harness: $*" >&2; }

unavailable() {
    log "cannot run here: $*"
    exit 77
}

check() {
    [[ $(id -u) -eq 0 ]] || unavailable "needs root (mounts, systemd-nspawn)"
    command -v systemd-nspawn >/dev/null 2>&1 || unavailable "no systemd-nspawn (apt-get install systemd-container)"
    command -v nsenter >/dev/null 2>&1 || unavailable "no nsenter (util-linux)"
    [[ -x $SYSTEMD_BIN ]] || unavailable "no $SYSTEMD_BIN (apt-get install systemd)"
    grep -qw overlay /proc/filesystems || modprobe overlay 2>/dev/null || unavailable "no overlayfs in this kernel"
    grep -qw overlay /proc/filesystems || unavailable "no overlayfs in this kernel"
}

if [[ $# -lt 1 ]]; then
    sed -n '2,45p' "${BASH_SOURCE[0]}" >&2
    exit 2
fi
if [[ "$1" == "--check" ]]; then
    check
    exit 0
fi
check
[[ -x "$VENV/bin/python" ]] || { log "no venv at $VENV (set SYSD_VENV)"; exit 2; }
[[ -r "$CONFIG" ]] || { log "no config $CONFIG (set SYSD_CONFIG)"; exit 2; }
VENV="$(cd "$VENV" && pwd -P)"  # a symlinked venv: bind its real folder
if [[ "$1" == "pytest" ]]; then
    shift
    set -- "$VENV/bin/python" -m pytest "$@"
fi

WORK=""
ROOT=""
NSPAWN_PID=""
CPID=""
CMD_PID=""
MACHINE="grind-sysd-$$"
cleanup() {
    local rc=$?
    trap - EXIT INT TERM HUP
    if [[ -n "$CMD_PID" ]] && kill -0 "$CMD_PID" 2>/dev/null; then
        # aborted (signal): `timeout` passes the TERM on to the command, then KILLs it after 10 s
        kill -TERM "$CMD_PID" 2>/dev/null
        wait "$CMD_PID" 2>/dev/null
    fi
    if [[ -n "$CPID" && -n "${SYSD_KEEP_LOG:-}" ]]; then
        { cat "$WORK/console.log" 2>/dev/null
          echo "=== journal ==="
          timeout 10 nsenter -t "$CPID" -a -- journalctl -b --no-pager -o short-monotonic 2>&1
        } >"$SYSD_KEEP_LOG" 2>&1
    fi
    if [[ -n "$NSPAWN_PID" ]] && kill -0 "$NSPAWN_PID" 2>/dev/null; then
        # SIGTERM: nspawn asks the container's systemd to power off (units get their stop sequence)
        kill -TERM "$NSPAWN_PID" 2>/dev/null
        for _ in $(seq 100); do kill -0 "$NSPAWN_PID" 2>/dev/null || break; sleep 0.1; done
        if kill -0 "$NSPAWN_PID" 2>/dev/null; then
            log "container did not power off within 10 s: killing it"
            [[ -n "$CPID" ]] && kill -KILL "$CPID" 2>/dev/null  # PID 1 of the namespace: all of it goes
            kill -KILL "$NSPAWN_PID" 2>/dev/null
        fi
        wait "$NSPAWN_PID" 2>/dev/null
    fi
    if [[ -n "$ROOT" ]] && mountpoint -q "$ROOT"; then
        umount "$ROOT" 2>/dev/null || umount -l "$ROOT" || log "could not unmount $ROOT"
    fi
    if [[ -n "$WORK" ]]; then
        if mountpoint -q "$WORK"; then
            umount "$WORK" 2>/dev/null || umount -l "$WORK" || log "could not unmount $WORK"
        fi
        rmdir "$WORK" 2>/dev/null || log "left $WORK behind"
    fi
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM
trap 'exit 129' HUP

WORK="$(mktemp -d /tmp/systemd_harness.XXXXXX)"
# the tmpfs keeps the upper layer (everything the container writes: journal, run outputs) in memory
mount -t tmpfs -o size=4G,mode=0755 "systemd_harness" "$WORK" || { log "tmpfs mount failed"; exit 125; }
mkdir -p "$WORK/upper" "$WORK/work" "$WORK/root"
ROOT="$WORK/root"
mount -t overlay overlay -o "lowerdir=/,upperdir=$WORK/upper,workdir=$WORK/work" "$ROOT" \
    || { log "overlay mount failed"; exit 125; }

# ---- the install, as an operator would do it (README "Running as services") ----
install -d -m 0755 "$ROOT/etc/systemd/system" "$ROOT/usr/local/bin" "$ROOT/etc/grind"
cp "$REPO_ROOT"/configs/systemd/*.service "$ROOT/etc/systemd/system/"
for role in plant controller; do
    cat >"$ROOT/usr/local/bin/grind-$role" <<EOF
#!/bin/sh
# systemd_harness: stands in for the console script \`pip install .\` would put here (same PID: exec)
PYTHONPATH=$(printf '%q' "$REPO_ROOT")\${PYTHONPATH:+:\$PYTHONPATH} exec $(printf '%q' "$VENV/bin/grind-$role") "\$@"
EOF
    chmod 0755 "$ROOT/usr/local/bin/grind-$role"
    install -m 0644 "$CONFIG" "$ROOT/etc/grind/$role.yaml"
done
# the pair's run key (security.mode mac): `grind keygen`, as the README's install does; a config names it
# with security: {key_path: /etc/grind/rig.key}
PYTHONPATH="$REPO_ROOT" "$VENV/bin/python" -m grind.cli keygen "$ROOT/etc/grind/rig.key" >/dev/null \
    || { log "grind keygen failed"; exit 125; }
# a fresh machine-id: the journal of this boot is the container's own
rm -f "$ROOT/etc/machine-id"
: >"$ROOT/etc/machine-id"

binds=(--bind-ro="$REPO_ROOT")
[[ "$VENV" == "$REPO_ROOT"/* ]] || binds+=(--bind-ro="$VENV")
systemd-nspawn -q -D "$ROOT" -M "$MACHINE" --register=no --keep-unit --private-network \
    --capability=CAP_IPC_LOCK "${binds[@]}" -b -- systemd.firstboot=off systemd.unit=basic.target \
    </dev/null >"$WORK/console.log" 2>&1 &
NSPAWN_PID=$!

# the container's PID 1: a descendant of nspawn whose innermost PID (last NSpid field) is 1
find_pid1() {
    local st pid
    for st in /proc/[0-9]*/status; do
        pid="${st#/proc/}"; pid="${pid%/status}"
        [[ $pid == "$NSPAWN_PID" ]] && continue
        awk '/^NSpid:/ { exit !(NF >= 3 && $NF == 1) }' "$st" 2>/dev/null || continue
        local p="$pid"
        while [[ -n "$p" && "$p" != 1 && "$p" != 0 ]]; do
            p="$(awk '/^PPid:/ {print $2}' "/proc/$p/status" 2>/dev/null)"
            if [[ "$p" == "$NSPAWN_PID" ]]; then
                echo "$pid"
                return 0
            fi
        done
    done
    return 1
}
t0=$SECONDS
while [[ -z "$CPID" ]]; do
    kill -0 "$NSPAWN_PID" 2>/dev/null || { log "systemd-nspawn exited:"; cat "$WORK/console.log" >&2; exit 125; }
    (( SECONDS - t0 > BOOT_TIMEOUT_S )) && { log "no container PID 1 after $BOOT_TIMEOUT_S s"; exit 125; }
    CPID="$(find_pid1)" || sleep 0.05
done
# until PID 1 has its private bus socket up, systemctl cannot connect: retry until the boot deadline
while :; do
    state="$(timeout "$BOOT_TIMEOUT_S" nsenter -t "$CPID" -a -- systemctl is-system-running --wait 2>&1)"
    [[ "$state" == *"Failed to connect"* ]] || break
    (( SECONDS - t0 > BOOT_TIMEOUT_S )) && break
    sleep 0.05
done
case "$state" in
    running|degraded) ;;
    *) log "container did not boot (is-system-running: ${state:-timeout})"; cat "$WORK/console.log" >&2
       exit 125 ;;
esac
log "container $MACHINE up in $((SECONDS - t0)) s (PID 1 = $CPID here, system $state)"

export SYSD_PID="$CPID" SYSD_ROOT="$ROOT" SYSD_MACHINE="$MACHINE" SYSD_REPO="$REPO_ROOT" SYSD_VENV="$VENV"
cd "$REPO_ROOT" || exit 2
# in the background + wait: bash runs a trap only once the foreground command is done, wait returns at once
timeout --kill-after=10 "$TIMEOUT_S" "$@" </dev/null &
CMD_PID=$!
wait "$CMD_PID"
rc=$?
CMD_PID=""
if [[ $rc -eq 124 || $rc -eq 137 ]]; then
    log "timed out after ${TIMEOUT_S} s"
    rc=124
fi
exit "$rc"
