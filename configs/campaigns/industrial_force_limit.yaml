# Robustness campaign: how often does each force-control law hold over the spread of an industrial cell?
# Each draw samples the sensor chain, the controller's arm model and the command delay (ranges from
# ../../shared/design/plant-realism.md, "Recommended"), then runs on every case x every law.
#   .venv/bin/grind campaign configs/campaigns/industrial_force_limit.yaml --out runs/campaign_industrial
# Format: docs/campaigns.md.
name: industrial_force_limit
base: ../case3_1khz_force_limit.yaml   # 1 kHz control, one cycle of delay, 20 kHz physics, F_nmax 150 N
seed: 20261217
samples: 200
set:
  scenario.passes: 1
vary:
  # F/T sensor: a per-run bias of +-1 N (2 sigma), untared; 0.1-0.45 N rms noise; a 100 Hz (harsh) to
  # 1 kHz first-order low-pass (250 Hz typical)
  plant.sensor.bias_N.0: normal(0.0, 0.5)
  plant.sensor.bias_N.1: normal(0.0, 0.5)
  plant.sensor.noise_std_N: uniform(0.1, 0.45)
  plant.sensor.lowpass_hz: loguniform(100, 400)
  # sensor latency 0.3 / 1 / 2 ms at a 1 kHz control rate: one or two cycles from sample to torque
  plant.command_delay_cycles: choice([1, 2])
  # the controller's arm model: link masses known to 5 % (1 sigma)
  control.nominal_arm.link_masses_kg.0: normal(2.0, 0.1)
  control.nominal_arm.link_masses_kg.1: normal(2.0, 0.1)
cases:
  lump_1mm: {}   # the base's 1 mm lump (10 mm wide, 3 mm flanks)
  lump_0p1mm:
    workpiece.features: [{kind: lump, center_mm: 15.0, height_mm: 0.1, width_mm: 10.0, edge_mm: 3.0}]
  pit_1mm:
    workpiece.features: [{kind: pit, center_mm: 15.0, depth_mm: 1.0, width_mm: 5.0, edge_mm: 0.5}]
grid:
  control.law: [paper, admittance, force_limit]
criteria:
  # issue 19's targets for the industrial cell
  peak: fn_max_N <= 1.03 * F_nmax_N
  nominal: abs(fn_nominal_N - 60) <= 3
  gouge: gouge_max_mm <= 0.05
