# yaml-language-server: $schema=fusionkit.schema.json
# The paper's reference experiment, test 2 (Keighobadi et al. 2021, section 4 and Table 4), simulated:
# a ground vehicle, 550 s with more manoeuvres, stationary 100 s in all (the first 40 s, then four stops); IMU at 50 Hz, GPS at 1 Hz.
# Calibration as in the paper: gyro on-off bias over the stationary alignment, centripetal compensation
# with GPS speed, tilt-compensated magnetometer heading with the five-term swing table fitted against
# GPS course, GPS course as the heading aid above 2 m/s and the magnetometer heading otherwise (Eq. 9).
name: paper_test2
chunk: 1 s
nodes:
  sim:
    plugin: sim_vehicle
    params: {preset: test2, seed: 1}
  gyro_cal:
    plugin: gyro_bias
    inputs: {gyro: sim.gyro, accel: sim.accel}
    params: {mode: given, window_start: 0 s, window_end: 40 s}   # the initial standstill
  accel_cal:
    plugin: centripetal
    inputs: {accel: sim.accel, gyro: gyro_cal.gyro, gps: sim.gps}
  mag_heading:
    plugin: tilt_heading
    inputs: {mag: sim.mag, accel: accel_cal.accel}
  swing:
    # The paper fits its table over 5 s; at 1 Hz that is five equations for five unknowns over a
    # heading span of a few degrees, which the fit refuses as ill-conditioned. 240 s of driving
    # covers the route's first loop, so every heading is seen.
    plugin: heading_swing
    inputs: {heading: mag_heading.heading, gps: sim.gps}
    params: {window: 240 s}
  course:
    plugin: gps_course
    inputs: {gps: sim.gps}
    params: {min_speed: 2 m/s}
  bplpo:
    plugin: bplpo
    inputs: &aided {gyro: gyro_cal.gyro, accel: accel_cal.accel, gps_heading: course.heading,
                    mag_heading: swing.heading}
    params: {mode: recursive}
  ekf:
    plugin: ekf
    inputs: *aided
  mekf_gps:
    # The GPS-aided quaternion filter beside the paper's pair: raw gyro (it estimates the bias itself, at
    # the standstill and while driving; prior 3 deg/s, the turn-on bias of Table 1), raw accelerometer
    # (the GPS velocity gives the dynamic acceleration: one gravity update per fix from the interval's
    # mean specific force minus delta v / T), GPS course as heading aid above gps_min_speed, and the
    # swing-calibrated magnetometer heading (the paper's Eq. 9 aid) for the heading at standstill.
    # Vehicle parameters: chosen by leave-one-drive-out on the KITTI drives (benchmarks/loo_sweep.py
    # kitti; benchmarks/accuracy.md section 5; their physical arguments in configs/kitti.yaml), not on
    # this simulation. It estimates the accelerometer bias too (accel_bias_sigma0 0.02 g, Table 1's turn-on
    # figure, the prior, not tuned).
    plugin: mekf
    inputs: {gyro: sim.gyro, accel: sim.accel, gps: sim.gps, mag_heading: swing.heading}
    params: {gyro_bias_sigma0: 3 deg/s, rest_gyro_threshold: 0.5 deg/s, gyro_noise: 0.001, accel_noise: 0.5, gps_course_noise: 3 deg, gps_min_speed: 0.5 m/s, gps_lever_arm: -0.5 m, accel_dynamic_time: 0.2 s, accel_bias_sigma0: 0.02 g, gyro_scale_noise: 0, gyro_gap_noise: 0.35, gps_velocity_correlation_time: 5 s}
evaluate:
  windows: ["40:"]   # after the stationary alignment, as the paper's statistics
