# Robustness campaign: how often does each force-control law hold on an industrial cell, over the spread
# of sensors, drives, calibrations and processes such cells see? The base is the industrial plant preset
# (configs/plants/industrial.yaml, every value sourced in docs/plant.md); each draw moves its values
# within the ranges of ../../shared/design/plant-realism.md ("Recommended"), then runs on every case x
# every law.
#   .venv/bin/grind campaign configs/campaigns/industrial_force_limit.yaml --out runs/campaign_industrial
# Format: docs/campaigns.md.
name: industrial_force_limit
# 1 kHz control, one cycle of delay, 20 kHz physics, F_nmax 150 N, and what a cell does about the industrial
# plant (docs/robust_control.md): the joints' friction compensated at 0.816 / 0.384 Nm (the drawn Coulomb
# friction below makes that an identification error of -40 to +34 % on joint 1), integral action in the
# position loop, a cap margin for the spindle; paper's law: none of these (they apply to force_limit and
# admittance)
base: ../../../configs/case3_1khz_force_limit_industrial.yaml
plant: industrial
seed: 20261217
samples: 200
set:
  scenario.passes: 1
  # what a cell does about it (docs/robust_control.md): tare the F/T sensor in the air, register the part
  # by a touch-off and hold a regulated 60 N nominal
  control.tare.enabled: true
  control.nominal_force_N: 60.0
  control.torque_scale.enabled: true
  control.torque_scale.adapt: false
  control.torque_scale.force_compensation_fraction: 0.96
vary:
  # F/T sensor (1 kHz sample-and-hold in the preset): a per-run bias of +-1 N (2 sigma), untared;
  # 0.1-0.45 N rms noise; the low-pass from harsh (100 Hz) to below Nyquist; 0.3 / 1 / 2 ms latency
  plant.sensor.bias_N.0: normal(0.0, 0.5)
  plant.sensor.bias_N.1: normal(0.0, 0.5)
  plant.sensor.noise_std_N: uniform(0.1, 0.45)
  plant.sensor.lowpass_hz: loguniform(100, 450)
  plant.sensor.latency_s: choice([0.0003, 0.001, 0.002])
  # drives: torque bandwidth 1-2 kHz, torque-constant error +-5 %
  plant.drive.bandwidth_hz: uniform(1000, 2000)
  plant.drive.torque_constant_error_pct.0: uniform(-5, 5)
  plant.drive.torque_constant_error_pct.1: uniform(-5, 5)
  # joints: Coulomb friction 0.3-0.7 % of the 204 / 96 Nm drive torque (Franka fit; docs/plant.md), the top
  # held at the preset's static friction (1.37 / 0.65 Nm: static >= Coulomb)
  plant.joints.coulomb_Nm.0: uniform(0.61, 1.37)
  plant.joints.coulomb_Nm.1: uniform(0.29, 0.65)
  # calibration: absolute accuracy of a few tenths of a mm, part registration likewise
  plant.calibration.link_length_error_mm.0: normal(0.0, 0.2)
  plant.calibration.link_length_error_mm.1: normal(0.0, 0.2)
  plant.calibration.surface_offset_mm: normal(0.0, 0.2)
  plant.calibration.surface_tilt_deg: normal(0.0, 0.1)
  # process: grinding coefficients drifting -10 to -30 % over a run; spindle ripple 2-5 % of Fn
  plant.process.coefficient_drift_pct: uniform(-30, -10)
  plant.process.spindle_vibration_pct.0: uniform(2, 5)
  # one or two control cycles from sample to torque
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
  control.law: [force_limit]
criteria:
  # the industrial cell's targets: peak within 3 % of the cap, nominal within 3 N of 60 N after 0.2 s of
  # contact, gouge at most 0.05 mm
  peak: fn_max_N <= 1.03 * F_nmax_N
  nominal: abs(fn_nominal_settled_N - 60) <= 3
  gouge: gouge_max_mm <= 0.05
