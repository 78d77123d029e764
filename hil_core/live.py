"""Pieces of the live shell shared by the plant emulator and the controller daemon: opening this side's
end of the configured transport, the real-time setup that both apply, and the start-line wording."""

from __future__ import annotations

import os

from hil_core.config import Config, ConfigError
from hil_core.transports import TRANSPORTS

MLOCK_NOTE = " (mlockall skipped: telemetry is on)"
SCHED_RESET_ON_FORK = 0x40000000  # <linux/sched.h>: or-ed into the policy sched_getscheduler returns


def authenticator(cfg: Config):
    """The run key's Authenticator (None with security.mode off); a missing / too open key file is a
    ConfigError naming security.key_path (exit 2)."""
    from protocol.security import KeyFileError, authenticator_for

    try:
        return authenticator_for(cfg.security)
    except KeyFileError as e:
        raise ConfigError("security.key_path", str(e)) from None


def open_transport(cfg: Config, role: str):
    """This side's end of the configured transport (hil_core/transports.py); inbound messages are accepted
    only from the paired peer and, with security.mode mac, only when their MAC verifies with the run key."""
    t = cfg.transport
    peer = t.inbound.peer_sender_id or (t.controller_sender_id if role == "plant" else t.plant_sender_id)
    inbound = t.inbound.model_copy(update={"peer_sender_id": peer})
    security = {"auth": authenticator(cfg), "restart_holdoff_s": cfg.security.restart_holdoff_s}
    return TRANSPORTS.get(t.kind).factory(cfg, role, inbound, t.faults if t.faults.enabled else None, **security)


def transport_description(cfg: Config, role: str) -> str:
    """The start line's transport part, with its security (a run with security.mode off says so)."""
    from protocol.security import describe

    describe_transport = TRANSPORTS.get(cfg.transport.kind).hook("describe")
    where = describe_transport(cfg, role) if describe_transport else cfg.transport.kind
    return f"{where}, {describe(cfg.security)}"


def spin_us_for(period_s: float) -> float:
    """Busy-wait before each deadline: 200 us at 1 kHz, at most a quarter period at higher rates (a spin of a
    whole period at 5 kHz kept both loops on the CPU at SCHED_FIFO and starved the transport's threads)."""
    return min(200.0, period_s * 1e6 / 4.0)


def rt_config(rt, telemetry_on: bool):
    """The rt section to apply. With telemetry on, no mlockall: Rerun maps large regions, and locking
    them (MCL_CURRENT, or MCL_FUTURE as they come) cost 4-8 s of system time per second run and stalls of
    the loop of 100+ ms here. In strict mode that conflict is a config error rather than a silent change."""
    if telemetry_on and rt.mlockall:
        if rt.strict:
            raise ConfigError("rt.mlockall", "strict real-time with mlockall cannot run with telemetry on "
                              "(set telemetry.sink=off / --rerun off, or rt.mlockall=false)")
        return rt.model_copy(update={"mlockall": False})
    return rt


def io_threads_fifo(rt) -> str:
    """Put the process under SCHED_FIFO (rt.priority - 30) BEFORE the transport starts its threads, so
    they inherit it (as the systemd units do with CPUSchedulingPolicy=fifo): a receive thread left at
    SCHED_OTHER was seen starved for 150 ms on a loaded 2-vCPU VM. apply_rt then raises the loop thread."""
    if not rt.sched_fifo:
        return "io threads inherited"
    prio = max(1, rt.priority - 30)
    try:
        policy = os.sched_getscheduler(0)
        # A unit's CPUSchedulingResetOnFork=yes sets SCHED_RESET_ON_FORK: the threads the transport starts
        # would NOT inherit FIFO. Setting the policy again (without the flag) clears it.
        reset_on_fork = bool(policy & SCHED_RESET_ON_FORK)
        policy &= ~SCHED_RESET_ON_FORK
        current = os.sched_getparam(0).sched_priority if policy == os.SCHED_FIFO else 0
        if policy != os.SCHED_FIFO or current < prio or reset_on_fork:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(max(prio, current)))
        how = " (from the unit)" if policy == os.SCHED_FIFO and current >= prio else ""
        # what the kernel has now, not what was asked
        if os.sched_getscheduler(0) != os.SCHED_FIFO:
            return "io threads SCHED_OTHER (the policy did not take)"
        return f"io threads FIFO {os.sched_getparam(0).sched_priority}{how}"
    except (OSError, AttributeError) as e:
        return f"io threads SCHED_OTHER ({e})"


def process_limits() -> str:
    """The limits a systemd unit asks for (LimitMEMLOCK=, LimitRTPRIO=, OOMScoreAdjust=) as the process
    really has them (soft limits, read back): in a container without CAP_SYS_RESOURCE, for one, they do
    not take effect. For the start line, e.g. 'limits memlock unlimited, rtprio 90, oom_score_adj -900'."""
    import resource

    def rlimit(which) -> str:
        soft = resource.getrlimit(which)[0]
        return "unlimited" if soft == resource.RLIM_INFINITY else str(soft)

    memlock = resource.getrlimit(resource.RLIMIT_MEMLOCK)[0]
    memlock_s = "unlimited" if memlock == resource.RLIM_INFINITY else f"{memlock // 1024}KiB"
    try:
        with open("/proc/self/oom_score_adj") as f:
            oom = f.read().strip()
    except OSError:
        oom = "?"
    return f"limits memlock {memlock_s}, rtprio {rlimit(resource.RLIMIT_RTPRIO)}, oom_score_adj {oom}"

