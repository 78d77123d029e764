"""Per-cycle span records of the live pair, for finding what is in the tail (a measurement aid, not product code).

Loaded by every Python process started with this directory on PYTHONPATH (as sitecustomize) and TAILPROBE=PREFIX
set; it does nothing otherwise. In `grind plant` / `grind controller` it wraps a few methods (the timer's sleep and
wait, the plant's cycle, send, wait for the answer and message handling, the controller's receive and command
send, both sides' heartbeat send and receive callback) to stamp time.monotonic_ns() into preallocated arrays, and
writes PREFIX_<role>_<pid>.npz at exit (the heartbeat callback split into its decode + queue and its wake put).
TP_DROP_HB_AFTER=N drops the heartbeats received after the first N (an experiment: what heartbeats cost the
loop); TP_HB_WAKE_ALWAYS=1 wakes the blocked receive on every heartbeat (transport.zenoh.heartbeat_wake_slack_ms 0); TP_STREAM_PERIOD=S sets the streamed outputs' flush period (1000: no flush in a short run). TAILPROBE_SCHED=1
adds the loop thread's schedstat (run and runqueue-wait ns) and getrusage (minor faults, context switches) per cycle: ~10 us a cycle more. Both processes read the same
CLOCK_MONOTONIC, so the spans join across them by state seq. bench/tailprobe/report.py reads the files:

    PYTHONPATH=bench/tailprobe TAILPROBE=/tmp/tp .venv/bin/python bench/bench_rt_path.py --rounds 1 --cycles 10000 \
        --pings 1000 --loop-s 1 --rate-hz 2000 --no-telemetry-leg
    .venv/bin/python bench/tailprobe/report.py /tmp/tp 2000

(one pair leg per run: the report takes the plant file that is there and the controller file whose seqs match.)
"""
# ruff: noqa
import os
if os.environ.get("TAILPROBE"):
    import atexit, resource, threading, time, gc
    import numpy as np
    _now = time.monotonic_ns
    _INF = float("inf")
    PFX = os.environ["TAILPROBE"]
    N = int(os.environ.get("TAILPROBE_N", "50000"))
    _fds = threading.local()
    HEAVY = bool(os.environ.get('TAILPROBE_SCHED'))
    def _schedstat():
        fd = getattr(_fds, "fd", None)
        if fd is None:
            fd = _fds.fd = os.open("/proc/thread-self/schedstat", os.O_RDONLY)
        a = os.pread(fd, 100, 0).split()
        return int(a[0]), int(a[1]), int(a[2])
    gcn = [0]
    gc.callbacks.append(lambda phase, info: gcn.__setitem__(0, gcn[0] + (phase == "start")))
    def install():
        import hil_core.stream as hs
        if os.environ.get("TP_STREAM_PERIOD"):
            hs.PERIOD_S = float(os.environ["TP_STREAM_PERIOD"])
            import inspect
            d = list(hs.TableStream.__init__.__defaults__); d[1] = hs.PERIOD_S
            hs.TableStream.__init__.__defaults__ = tuple(d)
        if os.environ.get("TP_SWITCH_US"):
            hs.GIL_SWITCH_INTERVAL_S = float(os.environ["TP_SWITCH_US"]) * 1e-6
            import sys as _s; _s.setswitchinterval(hs.GIL_SWITCH_INTERVAL_S)
        import hil_core.scheduler as sch
        import protocol.transport as tr
        import protocol.zenoh_transport as zt
        role = None
        import sys
        for a in sys.argv:
            if a in ("plant", "controller"):
                role = a; break
        rec = {}
        HB = np.zeros((20000, 3), dtype=np.int64)
        rec["HB"] = HB
        hbi = [0]
        ohb = zt.ZenohTransport._on_heartbeat
        drop_after = int(os.environ.get("TP_DROP_HB_AFTER", "0") or 0)
        wake_always = bool(os.environ.get("TP_HB_WAKE_ALWAYS"))
        def onhb(self, sample):
            if drop_after and hbi[0] >= drop_after:
                hbi[0] += 1
                return
            t0 = _now()
            if getattr(self, "_hold_heartbeats", False) and not wake_always:
                ohb(self, sample)  # held (the plant's timed loop): the transport's own callback keeps the bytes
                t1 = _now()
            else:
                self._on_sample(sample)
                t1 = _now()
                # the transport's own rule (heartbeat_wake_slack_ms) where it has one: no wake near the deadline;
                # TP_HB_WAKE_ALWAYS=1: decode here and wake on every heartbeat (the path before the hold)
                if wake_always or getattr(self, "_blocked_until", _INF) - time.monotonic() > getattr(self, "_hb_wake_slack_s", -1.0):
                    self._wake(-1)
            i = hbi[0]
            if i < len(HB):
                HB[i] = (t0, _now(), t1)
            hbi[0] = i + 1
        zt.ZenohTransport._on_heartbeat = onhb
        SH = np.zeros((20000, 2), dtype=np.int64)
        rec["SH"] = SH
        shi = [0]
        import hil_core.node as hn
        osh = hn.Node.send_heartbeat
        def sendhb(self, status, extra):
            t0 = _now()
            osh(self, status, extra)
            i = shi[0]
            if i < len(SH):
                SH[i] = (t0, _now())
            shi[0] = i + 1
        hn.Node.send_heartbeat = sendhb
        if role == "plant":
            import plant_emulator.node as pn
            import plant_emulator.daemon as pd
            # per cycle: deadline, sleep_ret, wake, send_ns, seq, compute_end, await_end, rx_ns,
            # run_ns0, wait_ns0, run_ns1, wait_ns1, minflt0, minflt1, nivcsw0, nivcsw1, nvcsw0, nvcsw1, gc0
            A = np.zeros((N, 20), dtype=np.int64)
            rec["A"] = A
            cur = {"k": -1}
            seq2k = {}
            oinit = sch.FixedRateTimer.__init__
            def init(self, *a, **kw):
                oinit(self, *a, **kw)
                osleep = self._sleep
                def sleep(s):
                    osleep(s)
                    cur["sleep_ret"] = _now()
                self._sleep = sleep
            sch.FixedRateTimer.__init__ = init
            owait = sch.FixedRateTimer.wait
            def wait(self, before_spin=None):
                cur["sleep_ret"] = 0
                t = owait(self, before_spin)
                cur["tick"] = t
                return t
            sch.FixedRateTimer.wait = wait
            ocycle = pn.PlantNode._cycle
            def cyc(self, k, wake_ns, lateness_us, closing=None):
                if k < N:
                    r = A[k]
                    t = cur.get("tick")
                    if t is not None:
                        r[0] = t[1]; r[1] = cur.get("sleep_ret", 0)
                    r[2] = wake_ns
                    if HEAVY:
                        a, b, _ = _schedstat(); ru = resource.getrusage(resource.RUSAGE_THREAD)
                        r[8], r[9], r[12], r[14], r[16] = a, b, ru.ru_minflt, ru.ru_nivcsw, ru.ru_nvcsw
                    r[18] = gcn[0]
                    cur["k"] = k
                    if k == 10:
                        rec["kernel"] = np.array([str(self.model.kernel_name), str(self.model.kernel_note), str(self.cfg.plant.warm_cycle), str(self.warm_ups), str(type(self.transport).__mro__)])
                out = ocycle(self, k, wake_ns, lateness_us, closing)
                if k < N:
                    A[k, 5] = _now()
                return out
            pn.PlantNode._cycle = cyc
            osend = tr.Transport.send_state
            def send_state(self, sender_id, seq, pt, send_ns, *rest):
                k = cur["k"]
                if 0 <= k < N:
                    A[k, 3] = send_ns; A[k, 4] = seq
                    seq2k[seq] = k
                return osend(self, sender_id, seq, pt, send_ns, *rest)
            tr.Transport.send_state = send_state
            oaw = pd.PlantDaemon._await_answer
            def aw(self, k, deadline_ns):
                oaw(self, k, deadline_ns)
                if k < N:
                    r = A[k]
                    r[6] = _now()
                    if HEAVY:
                        a, b, _ = _schedstat(); ru = resource.getrusage(resource.RUSAGE_THREAD)
                        r[10], r[11], r[13], r[15], r[17] = a, b, ru.ru_minflt, ru.ru_nivcsw, ru.ru_nvcsw
                    r[19] = gcn[0]
            pd.PlantDaemon._await_answer = aw
            oom = pn.PlantNode._on_message
            from protocol.messages import TorqueCommand
            def onm(self, msg, rx_ns):
                if type(msg) is TorqueCommand:
                    k = seq2k.get(msg.state_seq)
                    if k is not None and k < N and A[k, 7] == 0:
                        A[k, 7] = rx_ns
                return oom(self, msg, rx_ns)
            pn.PlantNode._on_message = onm
        elif role == "controller":
            # per state: seq, recv_ret_ns, cmd_sent_ns, run0, wait0, run1, wait1, nivcsw0, nivcsw1, minflt0, minflt1
            C = np.zeros((N, 11), dtype=np.int64)
            rec["C"] = C
            idx = {"i": 0}
            from protocol.messages import JointState
            orecv = zt.ZenohTransport.recv
            def recv(self, timeout_s=0.0):
                m = orecv(self, timeout_s)
                if type(m) is JointState:
                    i = idx["i"]
                    if i < N:
                        r = C[i]
                        r[0] = m.seq; r[1] = _now()
                        if HEAVY:
                            a, b, _ = _schedstat(); ru = resource.getrusage(resource.RUSAGE_THREAD)
                            r[3], r[4], r[7], r[9] = a, b, ru.ru_nivcsw, ru.ru_minflt
                    idx["i"] = i + 1
                return m
            zt.ZenohTransport.recv = recv
            osc = tr.Transport.send_command
            def send_command(self, sender_id, seq, state_seq, *rest):
                out = osc(self, sender_id, seq, state_seq, *rest)
                i = idx["i"] - 1
                if 0 <= i < N and C[i, 0] == state_seq:
                    r = C[i]
                    r[2] = _now()
                    if HEAVY:
                        a, b, _ = _schedstat(); ru = resource.getrusage(resource.RUSAGE_THREAD)
                        r[5], r[6], r[8], r[10] = a, b, ru.ru_nivcsw, ru.ru_minflt
                return out
            tr.Transport.send_command = send_command
        def dump():
            out = {k: v for k, v in rec.items()}
            out["gc_enabled"] = np.array([int(gc.isenabled())])
            out["gcn"] = np.array([gcn[0]])
            np.savez(f"{PFX}_{role}_{os.getpid()}.npz", **out)
        atexit.register(dump)
    try:
        install()
    except Exception as e:  # noqa
        import sys; print("tailprobe failed:", e, file=sys.stderr)
