# Case 3 retuned for a 1 kHz daemon: the paper's law with kn chosen from the discrete-time analysis.
# At 1 kHz with one cycle of delay, kn = 10 (eq. 18) is an unstable branch and the switch chatters;
# kn = 0.75 holds Fn within a few N of the cap (proportional force loop: a small steady offset above it)
# and cuts the full ~0.5 mm. Everything else is paper_case3_lump_1mm.yaml:
#   - lump: 10 mm wide at the base with 3 mm raised-cosine flanks (a smooth weld-bead-like bump),
#     centred 15 mm into a 30 mm scan; the part moves past the tool at v_w = 20 mm/s (1.5 s over the part,
#     1.8 s per pass with the 3 mm leads)
#   - arm: uniform rods, gravity in the arm's plane (-y); control at 1 kHz with one cycle of command
#     delay and 20 kHz physics (the rates of the live HIL rig)
scenario:
  name: case3_1khz_tuned
  passes: 2
workpiece:
  surface: {point_m: [0.6, 0.0], normal: [1.0, 0.0]}   # the paper's vertical surface X_w = 0.6 m
  length_mm: 30.0
  feed: workpiece
  feed_speed_mps: 0.02
  features:
    - {kind: lump, center_mm: 15.0, height_mm: 1.0, width_mm: 10.0, edge_mm: 3.0}
control:
  period_s: 0.001
  kp: 10000.0
  kv: 100.0
  kn: 0.75         # 2/3 of the largest stable kn at 1 kHz with one cycle of delay (grind analyze: 1.12)
  F_nmax_N: 150.0
  desired: {x_m: 0.600145, y_m: 0.1, elbow: 1}
plant:
  physics_rate_hz: 20000
  command_delay_cycles: 1
rt:
  # idle CPUs poll instead of halting while the daemons run (PM QoS, /dev/cpu_dma_latency, root): on the
  # 2-vCPU VM the pair's round trip p50 fell from ~320 to ~195 us and its unapplied cycles from ~0.5 % to
  # ~0.1 % (bench/bench_rt_path.py --variant, 2026-12-16). Costs a busy CPU when idle; null leaves it.
  cpu_dma_latency_us: 0
