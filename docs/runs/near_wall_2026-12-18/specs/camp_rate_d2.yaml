# force_limit-only copy of configs/campaigns/industrial_force_limit.yaml (docs/robust_control.md, "The near wall in figures");
# release_rate_N_per_s: null reproduces the configuration as it was before the key shipped
name: camp_rate_d2
base: ../../../../configs/case3_1khz_force_limit_industrial.yaml
plant: industrial
seed: 20261217
samples: 200
set:
  scenario.passes: 1
  control.tare.enabled: true
  control.nominal_force_N: 60.0
  plant.command_delay_cycles: 2
  control.force_limit.release_rate_N_per_s: 4500.0
vary:
  plant.sensor.bias_N.0: normal(0.0, 0.5)
  plant.sensor.bias_N.1: normal(0.0, 0.5)
  plant.sensor.noise_std_N: uniform(0.1, 0.45)
  plant.sensor.lowpass_hz: loguniform(100, 450)
  plant.sensor.latency_s: choice([0.0003, 0.001, 0.002])
  plant.drive.bandwidth_hz: uniform(1000, 2000)
  plant.drive.torque_constant_error_pct.0: uniform(-5, 5)
  plant.drive.torque_constant_error_pct.1: uniform(-5, 5)
  plant.joints.coulomb_Nm.0: uniform(0.61, 1.37)
  plant.joints.coulomb_Nm.1: uniform(0.29, 0.65)
  plant.calibration.link_length_error_mm.0: normal(0.0, 0.2)
  plant.calibration.link_length_error_mm.1: normal(0.0, 0.2)
  plant.calibration.surface_offset_mm: normal(0.0, 0.2)
  plant.calibration.surface_tilt_deg: normal(0.0, 0.1)
  plant.process.coefficient_drift_pct: uniform(-30, -10)
  plant.process.spindle_vibration_pct.0: uniform(2, 5)
  control.nominal_arm.link_masses_kg.0: normal(2.0, 0.1)
  control.nominal_arm.link_masses_kg.1: normal(2.0, 0.1)
cases:
  lump_1mm: {}
  lump_0p1mm:
    workpiece.features:
    - kind: lump
      center_mm: 15.0
      height_mm: 0.1
      width_mm: 10.0
      edge_mm: 3.0
  pit_1mm:
    workpiece.features:
    - kind: pit
      center_mm: 15.0
      depth_mm: 1.0
      width_mm: 5.0
      edge_mm: 0.5
grid:
  control.law:
  - force_limit
criteria:
  peak: fn_max_N <= 1.03 * F_nmax_N
  nominal: abs(fn_nominal_settled_N - 60) <= 3
  gouge: gouge_max_mm <= 0.05
