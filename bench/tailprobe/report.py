"""Read bench/tailprobe's files of one live pair run: the spans of the cycles whose command was applied against
those whose command was not (its answer came after the next cycle's drain), and how often the lost cycles sit next
to a heartbeat. Usage: report.py PREFIX [RATE_HZ]"""
# ruff: noqa
import glob
import sys

import numpy as np

pfx = sys.argv[1]
rate = float(sys.argv[2]) if len(sys.argv) > 2 else 2000.0
period_ns = 1e9 / rate
spin_ns = min(200e3, period_ns / 4)
PF = np.load(glob.glob(pfx + "_plant_*.npz")[0])
P = PF["A"]
n = int((P[:, 2] > 0).sum())
P = P[:n]
seqs = set(P[:, 4].tolist())
CF = max((np.load(f) for f in glob.glob(pfx + "_controller_*.npz")), key=lambda c: len(seqs & set(c["C"][:, 0].tolist())))
C = CF["C"]
m = int((C[:, 1] > 0).sum())
C = C[:m]
cs = {int(s): i for i, s in enumerate(C[:, 0])}
dl, sl, wk, snd, seq, ce, ae, rx = (P[:, i] for i in range(8))
nxt = np.r_[wk[1:], 0]
ok = (rx > 0) & (rx <= nxt)
ok[-1] = ok[0] = True  # the last has no next cycle; cycle 0's state went out while priming
bad = ~ok
ci = np.array([cs.get(int(s), -1) for s in seq])
has = ci >= 0
ci2 = np.maximum(ci, 0)
c_rx, c_tx = np.where(has, C[ci2, 1], 0), np.where(has, C[ci2, 2], 0)
spans = [
    ("wake late (wake - deadline)", (wk - dl) / 1e3),
    ("sleep's return - (deadline - spin)", np.where(sl > 0, (sl - (dl - spin_ns)) / 1e3, np.nan)),
    ("state sent, after the wake", (snd - wk) / 1e3),
    ("plant cycle (wake - end of _cycle)", (ce - wk) / 1e3),
    ("plant send -> controller has it", (c_rx - snd) / 1e3),
    ("controller: state in -> command put", (c_tx - c_rx) / 1e3),
    ("command put -> plant took it", (rx - c_tx) / 1e3),
    ("round trip", (rx - snd) / 1e3),
    ("plant loop thread runqueue wait", (P[:, 11] - P[:, 9]) / 1e3),
    ("plant involuntary switches", (P[:, 15] - P[:, 14]).astype(float)),
    ("plant minor faults", (P[:, 13] - P[:, 12]).astype(float)),
    ("gc collections in the cycle", (P[:, 19] - P[:, 18]).astype(float)),
    ("controller runqueue wait", np.where(has, (C[ci2, 6] - C[ci2, 4]) / 1e3, np.nan)),
]
print(f"cycles {n}, not applied {bad.sum()} ({bad.sum() * 1e6 / n:.0f} per million); gc enabled: plant "
      f"{int(PF['gc_enabled'][0])}, controller {int(CF['gc_enabled'][0])}")
print(f"{'span (us)':38s} {'applied p50 p90 p99':>26s} | {'not applied p50 p90 p99':>26s}")


def pct(x, sel):
    x = x[sel]
    x = x[np.isfinite(x)]
    return "-" if not len(x) else " ".join(f"{v:8.1f}" for v in np.percentile(x, [50, 90, 99]))


for name, x in spans:
    print(f"{name:38s} {pct(x, ok & has):>26s} | {pct(x, bad & has):>26s}")
badk = np.where(bad)[0]
print("not applied at (ms from the first cycle):", np.round((wk[badk] - wk[0]) / 1e6).astype(int).tolist()[:200])
# do the lost cycles line up with a period (bench/stall_period.py gives the same figure for a bare FIFO sleeper)?
sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[2]))
from hil_core.timing import periodicity  # noqa: E402

print("lost cycles' alignment with a period:", periodicity(dl[bad] / 1e6))
for name, f, key in [("heartbeat received by the plant (callback)", PF, "HB"), ("heartbeat sent by the plant", PF, "SH"),
                     ("heartbeat received by the controller", CF, "HB"), ("heartbeat sent by the controller", CF, "SH")]:
    if key not in f:
        continue
    hb = f[key]
    hb = hb[(hb[:, 0] > wk[0]) & (hb[:, 0] < wk[-1])]
    if not len(hb):
        continue
    dur = (hb[:, 1] - hb[:, 0]) / 1e3
    near = lambda w: np.any((hb[:, 1] > w - 600e3) & (hb[:, 0] < w + 500e3))
    hit = sum(near(wk[k]) for k in badk)
    chance = np.mean([near(w) for w in wk[::10]])
    print(f"{name}: {len(hb)}, {np.percentile(dur, 50):.0f} / {np.percentile(dur, 99):.0f} us (p50 / p99); lost "
          f"cycles within -0.6..+0.5 ms of one: {hit} of {len(badk)} (all cycles: {chance:.3f})")
