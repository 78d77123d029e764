# Paper case 3 (Fig. 5): a 1 mm lump; the normal force is capped at F_nmax = 150 N by the kn switch.
# Eq. 17 positions, eq. 18 gains. What the paper leaves open, chosen here:
#   - lump: 10 mm wide at the base with 3 mm raised-cosine flanks (a smooth weld-bead-like bump),
#     centred 15 mm into a 30 mm scan; the part moves past the tool at v_w = 20 mm/s (1.5 s over the part,
#     1.8 s per pass with the 3 mm leads)
#   - arm: uniform rods, gravity in the arm's plane (-y); control at 1 kHz with one cycle of command
#     delay and 20 kHz physics (the rates of the live HIL rig)
scenario:
  name: paper_case3_lump_1mm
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
  kn: 10.0
  F_nmax_N: 150.0
  desired: {x_m: 0.600145, y_m: 0.1, elbow: 1}
plant:
  physics_rate_hz: 20000
  command_delay_cycles: 1
