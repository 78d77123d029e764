# The industrial preset with the friction of a heavier-geared arm: Coulomb 2.0 Nm / static 2.6 Nm on both
# joints (1 % of the controller's 200 Nm clamp arm.tau_max_Nm; 1.0 / 2.1 % of the 204 / 96 Nm drive this
# arm needs, the low end of plant-realism.md's "1-5 % of rated"). Everything else is industrial.yaml.
# An industrial grinding cell's imperfections, all at once. Every value and its source: docs/plant.md
# (from /work/shared/design/plant-realism.md; "assumption" where that table is silent).
# Use: `grind sim CONFIG --plant industrial`, or `plant: {preset: industrial}`; keys set in the config's own
# plant section win over these.
plant:
  sensor:
    sample_rate_hz: 1000.0         # Bota: 1000 Hz sampling
    lowpass_hz: 250.0              # Bota: 252 Hz cut-off at 1000 Hz; recommended 250 Hz
    lowpass_order: 2               # 2nd-order Butterworth
    latency_s: 0.001               # ATI EtherCAT: up to 1 ms
    noise_std_N: 0.25              # ATI Axia: 0.05 % of a 500 N full scale
    lsb_N: 0.01                    # Robotiq FT300: 0.01 N per LSB
    range_N: 500.0                 # the 500 N sensor of the noise figure
    bias_N: [1.0, -0.8]            # a per-run bias of +-1 N (changes between driver restarts)
    bias_drift_N_per_s: [0.02, 0.02]  # assumption: slow thermal drift
    seed: 0
  drive:
    bandwidth_hz: 1500.0           # drive torque bandwidth 1-2 kHz (2nd order)
    damping: 0.7                   # assumption: a well-tuned current loop
    torque_constant_error_pct: [3.0, -3.0]  # torque-constant error +-5 %
    ripple_pct: 1.5                # ripple 1-2 %
    ripple_periods_per_rev: 600.0  # assumption: 6 per motor revolution x a 100:1 gear
  joints:
    coulomb_Nm: [2.0, 2.0]         # Coulomb 1-5 % of rated torque (1 % of arm.tau_max_Nm = 200 Nm: harsh)
    static_Nm: [2.6, 2.6]          # static friction 1.2-1.5 x Coulomb
    stribeck_velocity_radps: 0.1   # Stribeck velocity 0.05-0.2 rad/s
    viscous_Nms: [0.5, 0.5]        # assumption
    stiffness_Nm_per_rad: [85000.0, 28000.0]  # CSF-32 harmonic drive K3 ~ 9.8e4; first mode ~100 Hz here
    damping_Nms_per_rad: [7.8, 2.3]  # modal damping ratio ~3 % (2-3.6 %)
    motor_inertia_kgm2: [0.3, 0.1]   # assumption: servo rotor x a 100:1 gear squared
    backlash_arcmin: [0.3, 0.3]    # harmonic drives: 10-30 arcsec of lost motion
  calibration:
    link_length_error_mm: [0.3, -0.2]   # absolute accuracy: a few tenths of a mm after calibration
    joint_offset_error_deg: [0.01, -0.01]  # ~0.1 mm at the tool
    surface_offset_mm: 0.2         # part registration: a few tenths of a mm
    surface_tilt_deg: 0.1
  process:
    spindle_vibration_pct: [3.0, 2.0]  # spindle sinusoid + 2nd harmonic at 2-5 % of Fn
    coefficient_drift_pct: -20.0   # grinding coefficients drifting -10 to -30 % over a run
    grinding_ratio: 30.0           # assumption: a conventional wheel (G ~ 10-100)
