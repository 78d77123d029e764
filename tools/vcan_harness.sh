#!/usr/bin/env bash
# Run a command inside Debian's stock kernel under QEMU (virtme-ng, TCG) with a vcan0 interface.
#
# Why: the development/CI kernel has no CAN support at all (CONFIG_CAN unset), so real SocketCAN/vcan
# only exists inside a guest kernel. virtme-ng boots /boot/vmlinuz-* over the host root filesystem
# (read-only, with tmpfs overlays on /tmp, /var, /etc, ...), so the venv and the repo are visible
# unchanged. KVM hangs at boot on this machine kind, so we force TCG (--disable-kvm): ~30x slower.
#
# Usage:
#   tools/vcan_harness.sh <command> [args...]         any command, run in the repo root inside the guest
#   tools/vcan_harness.sh pytest [pytest args...]     shorthand: the venv's pytest, cache plugin off
#                                                     (the repo is read-only inside the guest)
# Examples:
#   tools/vcan_harness.sh pytest -m vcan tests/test_vcan.py -q
#   tools/vcan_harness.sh candump -n 1 vcan0
#
# Environment (all optional):
#   VCAN_KERNEL      kernel image (default: newest /boot/vmlinuz-*)
#   VCAN_TIMEOUT_S   wall-clock limit for boot + command (default 900); 124 on expiry
#   VCAN_MEMORY      guest memory (default 2G);  VCAN_CPUS  guest vCPUs (default 2)
#   VCAN_OUT_DIR     host directory made writable inside the guest at the same path (for logs,
#                    captures); exported to the command as VCAN_OUT_DIR
#   VCAN_ENV         space-separated names of host environment variables to pass into the guest
#                    (virtme-ng does not forward the host environment)
# Exit status: the inner command's, 124 on timeout, 125 if the guest never reported a status
# (boot failure, panic), 2 on usage errors.
#
# Apt packages needed: qemu-system-x86, linux-image-amd64 (vcan module ships with it); can-utils for
# candump. PyPI: virtme-ng (in the venv's test extra). Tested with virtme-ng 1.42, QEMU 7.2,
# linux 6.1.0-58-amd64.
set -u

REPO_ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV_BIN="$REPO_ROOT/.venv/bin"

if [[ $# -lt 1 ]]; then
    sed -n '2,30p' "${BASH_SOURCE[0]}" >&2
    exit 2
fi

# vng calls virtme-run by name, so the venv's bin/ must be on PATH (on the host and in the guest).
export PATH="$VENV_BIN:$PATH"
if ! command -v vng >/dev/null 2>&1; then
    echo "vcan_harness: vng not found (pip install virtme-ng into $REPO_ROOT/.venv)" >&2
    exit 2
fi
if ! command -v qemu-system-x86_64 >/dev/null 2>&1; then
    echo "vcan_harness: qemu-system-x86_64 not found (apt-get install qemu-system-x86)" >&2
    exit 2
fi

KERNEL="${VCAN_KERNEL:-$(ls -1 /boot/vmlinuz-* 2>/dev/null | sort -V | tail -n 1)}"
if [[ -z "$KERNEL" || ! -r "$KERNEL" ]]; then
    echo "vcan_harness: no readable kernel image (apt-get install linux-image-amd64, or set VCAN_KERNEL)" >&2
    exit 2
fi
TIMEOUT_S="${VCAN_TIMEOUT_S:-900}"

if [[ "$1" == "pytest" ]]; then
    shift
    set -- "$VENV_BIN/pytest" -p no:cacheprovider "$@"
fi

# The guest's exit status travels back through a writable 9p share: vng itself does propagate it,
# but a guest that panics or never boots must not look like success.
STATUS_DIR="$(mktemp -d /tmp/vcan_harness.XXXXXX)"
trap 'rm -rf "$STATUS_DIR"' EXIT

quoted_cmd="$(printf '%q ' "$@")"
env_exports=""
for name in ${VCAN_ENV:-}; do
    if [[ -n "${!name+x}" ]]; then
        env_exports+="export $name=$(printf '%q' "${!name}"); "
    fi
done
rw_args=(--rwdir="$STATUS_DIR")
if [[ -n "${VCAN_OUT_DIR:-}" ]]; then
    mkdir -p "$VCAN_OUT_DIR"
    VCAN_OUT_DIR="$(cd "$VCAN_OUT_DIR" && pwd)"
    rw_args+=(--rwdir="$VCAN_OUT_DIR")
    env_exports+="export VCAN_OUT_DIR=$(printf '%q' "$VCAN_OUT_DIR"); "
fi

inner="export PATH=$(printf '%q' "$PATH"); export PYTHONDONTWRITEBYTECODE=1; ${env_exports}
modprobe vcan && ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 && ip link set up vcan0 \
  || { echo 'vcan_harness: could not create vcan0' >&2; echo 125 > $STATUS_DIR/rc; exit 125; }
cd $(printf '%q' "$REPO_ROOT") && ${quoted_cmd} </dev/null
rc=\$?; echo \$rc > $STATUS_DIR/rc; exit \$rc"

# The boot, made shorter (under TCG every second of the guest is ~30 of a native one):
#   --force-9p: the root over 9p at once (virtiofsd does not start here: vng waited ~4 s, then fell back to 9p);
#   modprobe.blacklist: udev's coldplug loads a module for every device and CPU feature of QEMU's q35
#   machine; those named here (KVM for the emulated CPU's SVM/VMX, the CD-ROM, SCSI, SATA, watchdogs, mouse,
#   speaker, SMBus, the CPU's crypto helpers) have nothing to do with CAN, and loading them took ~40 s of
#   the ~75 s boot. vcan/can are not named: `modprobe vcan` above loads them.
BLACKLIST=kvm,kvm_amd,kvm_intel,sr_mod,cdrom,sg,ahci,libahci,libata,iTCO_wdt,iTCO_vendor_support,i6300esb
BLACKLIST+=,intel_pmc_bxt,lpc_ich,i2c_i801,i2c_smbus,psmouse,pcspkr,serio_raw,evdev,joydev,button
BLACKLIST+=,crct10dif_pclmul,crc32_pclmul,crc32c_intel,ghash_clmulni_intel,sha512_ssse3,sha256_ssse3
BLACKLIST+=,sha1_ssse3,aesni_intel,polyval_clmulni,polyval_generic,powernow_k8,amd64_edac,edac_mce_amd
BLACKLIST+=,ccp,sp5100_tco,k10temp,rapl,intel_rapl_msr,intel_rapl_common,bochs,drm,virtio_balloon
# Output goes through a pipe: with stdout and stderr redirected to one regular file, parts of the guest
# console output were lost in a trial run.
timeout --kill-after=10 "$TIMEOUT_S" \
    vng --disable-kvm --force-9p --run "$KERNEL" --memory "${VCAN_MEMORY:-2G}" --cpus "${VCAN_CPUS:-2}" \
        --append "modprobe.blacklist=$BLACKLIST" "${rw_args[@]}" --exec "$inner" </dev/null 2>&1 | cat
vng_rc=${PIPESTATUS[0]}

if [[ $vng_rc -eq 124 || $vng_rc -eq 137 ]]; then
    echo "vcan_harness: timed out after ${TIMEOUT_S} s" >&2
    exit 124
fi
if [[ ! -s "$STATUS_DIR/rc" ]]; then
    echo "vcan_harness: guest reported no exit status (vng exit $vng_rc)" >&2
    exit 125
fi
exit "$(cat "$STATUS_DIR/rc")"
