# Case 3's force-limiting law on the industrial plant preset, with what a cell does about that plant
# (docs/robust_control.md, "The industrial preset"): tare the F/T sensor in the air, register the part by a
# touch-off and hold a regulated 60 N nominal, compensate the joints' friction from an identified model,
# integral action in the position loop, a cap margin for the spindle's periodic force.
#   grind sim configs/case3_1khz_force_limit_industrial.yaml        (grind up: the same, live)
# The rest is case3_1khz_force_limit.yaml:
# Case 3 (the 1 mm lump) at the daemon's rate with the force-limiting law: Fn <= F_nmax by construction.
# control.law: force_limit keeps position control along the path (eqs. 9-10, the paper's kp and kv) and
# bounds the normal reference by the surface estimated from the measured force (inverse of the contact
# model) plus the depth at F_nmax, predicted across the one cycle of command delay (README, "Control laws
# at daemon rates"). Two passes: the first cuts the ~0.49 mm the cap allows, the second most of the rest.
# Everything else is paper_case3_lump_1mm.yaml:
#   - lump: 10 mm wide at the base with 3 mm raised-cosine flanks, centred 15 mm into a 30 mm scan;
#     the part moves past the tool at v_w = 20 mm/s (1.8 s per pass with the 3 mm leads)
#   - arm: uniform rods, gravity in the arm's plane (-y); control at 1 kHz with one cycle of command
#     delay and 20 kHz physics (the rates of the live HIL rig)
scenario:
  name: case3_1khz_force_limit_industrial
  passes: 2
workpiece:
  surface: {point_m: [0.6, 0.0], normal: [1.0, 0.0]}   # the paper's vertical surface X_w = 0.6 m
  length_mm: 30.0
  feed: workpiece
  feed_speed_mps: 0.02
  features:
    - {kind: lump, center_mm: 15.0, height_mm: 1.0, width_mm: 10.0, edge_mm: 3.0}
control:
  law: force_limit
  period_s: 0.001
  kp: 10000.0
  kv: 100.0
  F_nmax_N: 150.0
  desired: {x_m: 0.600145, y_m: 0.1, elbow: 1}
  force_limit:
    blend_mm: 0.02            # smooth minimum of path and limit over 20 um
    horizon_extra_cycles: 1.0 # predict an advancing surface delay + 1 periods ahead
    # the surface velocity filtered at 20 Hz, below the arm's first elastic mode (~100-120 Hz): at 100 Hz the
    # limit follows the mode and the cap oscillates (the 1 mm lump: 0-220 N at 120 Hz)
    surface_velocity_hz: 20.0
    # the spindle's periodic force is real and +5 % of the mean (grind analyze): the limit 7.5 N lower
    margin_N: 7.5
    # or more: 1.25 x the force's relative ripple rms as the law measures it on the flat (x F_nmax). Over the
    # campaign's spread the spindle's force is 2-5 % of Fn and the arm's first mode (~100 Hz, the spindle 95 Hz)
    # amplifies it more at two cycles of delay and 2 ms of latency; a fixed margin cannot know that
    # (docs/robust_control.md: 1.25 keeps the preset's lump removal within 5 %, 1.5 leaves it at 0.951)
    ripple_margin_gain: 1.25
    # the surface estimate is as old as the reading (1.9 ms of sensor chain here): predicted across that age as well
    # as the command delay, or an advancing flank's force runs ~8 N over the limit (k_c x age x its speed). The
    # campaign's 1 mm lump holds the cap in 75 of 100 draws with it, 67 without (docs/robust_control.md)
    horizon_includes_sensor_delay: true
    # the gears' stiffness as identified (the preset's CSF-32 figures, docs/plant.md): over a pit the tool, relieved of
    # the nominal force, would spring ~0.13 mm past the level the flat was cut to (the motor-side encoders do not see
    # the deflection) and meet the far wall there; the path is pulled back by that deflection below 10 N. The pit's
    # gouge 0.081 -> 0.067 mm, the rest as before; over the campaign's 20-draw smoke the pit holds the cap in 20 of 20
    # draws against 18 (docs/robust_control.md)
    gear_stiffness_Nm_per_rad: [85000.0, 28000.0]
    # by all of that deflection (release_scale 1). 0.25-0.35 keep the harsh preset's light contact after the pit
    # (all of it loses 15 ms there) and this preset's targets, but over the campaign's 200 draws 0.3 lets 5 pits go
    # over the cap (3 unstable, up to 962 N) where all of it holds every one (docs/robust_control.md, "The
    # pull-back's size")
    release_scale: 1.0
    # at the pit's near wall the force goes in ~7 ms, faster than the 3.4 ms-old reading: J^T F of the stale reading
    # pushes the motors ~40 um in while the gears unwind the tool ~56 um into the part. While the reading falls faster
    # than 4.5 kN/s under the nominal (armed after 0.15 s at the nominal, never from the cap), J^T F is left out and
    # the wound gears pull the motors back: the pit's gouge 0.068 -> 0.041 mm; over the campaign's 200 draws the cap
    # and the lumps as before, the pit's gouge 2 -> 5 and nominal 119 -> 123 of 200 (docs/robust_control.md, "The
    # near wall in figures")
    release_rate_N_per_s: 4500.0
  contact_model: {}           # the controller believes the plant's own grinding model
  tare: {enabled: true}       # zero the F/T reading in the air during the approach
  nominal_force_N: 60.0       # regulated: a touch-off registers the part, a drift correction holds it
  registration:
    # follows the -20 % coefficient drift (-11 %/s) within ~1-2 N; 0.12 s, not 0.1, keeps the rule's 45 deg
    # phase margin with the position loop's lag (grind analyze: 48.7 deg; 0.1 s gave 44.1)
    drift_time_constant_s: 0.12
    # the drift's rate as identified, carried while the correction waits on a feature: 80 % of the ~29 um/s the
    # preset's -20 % needs mid-pass in a one-pass run (the robust table's; the sine's nominal 54.2 -> 57.2 N;
    # docs/robust_control.md). The plant spreads its drift over the whole run: this file's two passes need
    # 13-16 um/s, so here it carries 1.5-1.9x the drift (pass 1's nominal 61.9 N at 0.013, 62.7 N at 0.024)
    drift_rate_mm_s: 0.024
    # ... and only while the tool is in contact (the force above 10 % of the nominal): not over a pit, not in the
    # air; the pit's nominal 62.6 -> 61.9 N, the campaign's pit nominal (force_limit) 52 -> 60 %
    drift_rate_contact_fraction: 0.1
    # once registered, with the force between 10 and 54 N (in contact, under the band: the sine's troughs) the
    # position integral along n only pushes in: what it unwound there (the tool past its path from the stale J^T F
    # and the gears' spring-back, not friction) it wound back in against friction on the next rise, the flat after
    # the sine 55.7 N while it did; with it 59-61 N, the sine's nominal 57.2 -> 61.1 N (docs/robust_control.md,
    # "The nominal after the touch-off and after the sine")
    light_contact_integral_hold_N: [10.0, 54.0]
    # the touch-off hands over with the position integral pushing ~3 N into the part (wound in against friction on
    # the slow approach): for 0.12 s after, while the 20 ms mean force is 1-6 N over the nominal, that push is let go
    # at 5 N/s per N of excess, and what is let go is kept aside and given back at once when, within 0.25 s of the
    # hand-over, the force rises over the nominal by more than 6 N (a feature's flank: the lumps meet it with the push
    # they had without the bleed; later the integral would have let it go on its own, so it is dropped); the drift
    # correction backs off at most 0.06 mm/s (drift lowers the force; a faster rise is a feature). The
    # step's nominal 63.3 -> 60.8 N, the lumps' removal 0.824 / 0.793 -> 0.842 / 0.809; over the campaign's 200
    # draws the cap in the same runs (docs/robust_control.md, "The touch-off's excess kept aside for the feature")
    handover_integral_bleed_per_s: 5.0
    handover_integral_bleed_restore_s: 0.25
    drift_backoff_max_mm_s: 0.06
  # the joints' Coulomb friction as identified: 80 % of the preset's 1.02 / 0.48 Nm (an identification 20 %
  # low, as a fit that leaves the Stribeck rise and the static excess out does)
  friction_compensation_Nm: [0.816, 0.384]
  # J^T F (eq. 10) sent as 98 % of the measured force, the drives' scale not identified (taken as 1): the 2 % left
  # acts as a spring beside the position loop's, so a drive that delivers more than its command no longer runs the
  # cap away. Over the campaign's 200 draws the cap 152 -> 177 of 200 on the 1 mm lump, nominal 128/81/126 ->
  # 148/109/130, gouge 80/55/6 -> 118/106/9, none unstable; 0.96 gains more but costs the preset's pit its gouge
  # (0.041 -> 0.066 mm) (docs/robust_control.md, "The contact force compensated short of all of it, re-measured")
  torque_scale: {enabled: true, adapt: false, force_compensation_fraction: 0.98}
  # integral action of the position loop (ki = kp x 20/s): what is left of the friction and the drives' 3 %
  # torque-constant error no longer holds the tool a deadband off its path
  position_integral_rad_s: 20.0
plant:
  preset: industrial
  physics_rate_hz: 20000
  command_delay_cycles: 1
rt:
  # idle CPUs poll instead of halting while the daemons run (PM QoS, /dev/cpu_dma_latency, root): on the
  # 2-vCPU VM the pair's round trip p50 fell from ~320 to ~195 us and its unapplied cycles from ~0.5 % to
  # ~0.1 % (bench/bench_rt_path.py --variant, 2026-12-16). Costs a busy CPU when idle; null leaves it.
  cpu_dma_latency_us: 0
