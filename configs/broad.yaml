# yaml-language-server: $schema=fusionkit.schema.json
# One BROAD trial (Laidig et al., Data 6(7):72, 2021): a hand-moved IMU at 285.7 Hz with an optical
# reference (sensor frame relative to ENU, aligned with gravity and magnetic north), turned into body
# FRD / NED by the source. Heading aid: tilt-compensated magnetometer heading (no GPS here). The
# evaluation reports the dataset's own metric (total, heading and inclination RMSE over the movement
# mask) because the source gives the movement channel, beside the Euler MV/SD.
#
# The paper's estimators are Euler-angle (ZYX) filters: their kinematics are singular at pitch +-90 deg,
# and BROAD's rotation trials pass through it (the dataset turns the IMU through every orientation),
# so large errors there are the model's limitation, not a tuning problem. benchmarks/accuracy.py
# measures how much of each trial's movement phase lies near pitch 90 deg.
name: broad
chunk: 1 s
nodes:
  imu:
    plugin: broad
    params: {path: ../../shared/data/broad/01_undisturbed_slow_rotation_A.mat}
  gyro_cal:
    # every BROAD trial starts with the IMU at rest (the shortest rest among the nine trials here is
    # about 26 s, 07_undisturbed_fast_rotation_B): 0 to 20 s is stationary in all of them
    plugin: gyro_bias
    inputs: {gyro: imu.gyro, accel: imu.accel}
    params: {mode: given, window_start: 0 s, window_end: 20 s}
  mag_heading:
    # No mag_ellipsoid: BROAD's magnetometer is delivered calibrated, and a fit from the trial itself
    # cannot come first: the rest phase has no rotation, the fit fails (not an ellipsoid, or coverage
    # too low) on the translation and magnet trials, and nothing calibrated would be output before the
    # fit window ends, inside the movement phase that is scored. benchmarks/accuracy.py measures the
    # fit over [0, 90) s per trial (hard iron, soft-iron diagonal, or why it failed).
    # Declination 0: the reference is aligned with magnetic north.
    plugin: tilt_heading
    inputs: {mag: imu.mag, accel: imu.accel}
    params: {tilt_from: accel, declination: 0 deg}
  bplpo:
    plugin: bplpo
    inputs: &aided {gyro: gyro_cal.gyro, accel: imu.accel, mag_heading: mag_heading.heading}
    params: {mode: recursive}
  ekf:
    plugin: ekf
    inputs: *aided
# no evaluate section: the whole trial; the BROAD metric applies the movement mask itself
