# Paper Fig. 6: the 1 mm lump of case 3 with kn = 0 always (position control only): ~300 N, lump removed.
# Same scenario (lump, feed, rates) as paper_case3_lump_1mm.yaml; see the comments there.
scenario:
  name: paper_fig6_position_only
  passes: 1
workpiece:
  surface: {point_m: [0.6, 0.0], normal: [1.0, 0.0]}   # the paper's vertical surface X_w = 0.6 m
  length_mm: 30.0
  feed: workpiece
  feed_speed_mps: 0.02
  features:
    - {kind: lump, center_mm: 15.0, height_mm: 1.0, width_mm: 10.0, edge_mm: 3.0}
control:
  law: paper      # eqs. 8-11 + 16 as the paper writes them (the reproduction stays honest)
  period_s: 0.001
  kp: 10000.0
  kv: 100.0
  kn: 0.0          # the force-feedback branch never acts
  F_nmax_N: 150.0
  desired: {x_m: 0.600145, y_m: 0.1, elbow: 1}
plant:
  physics_rate_hz: 20000
  command_delay_cycles: 1
