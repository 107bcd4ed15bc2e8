# yaml-language-server: $schema=fusionkit.schema.json
# The paper's scenario (Keighobadi et al. 2021, section 4) on a real car: KITTI raw OXTS drive
# 2011_09_30_drive_0033 (165 s, 10 Hz, Karlsruhe). The OXTS unit's own rates and specific force get the
# paper's Table 1 MEMS errors (inject_errors: white gyro noise 0.05 deg/s/sqrt(Hz), turn-on gyro bias
# 3 deg/s 1-sigma, bias instability 0.01 deg/s, accelerometer noise 0.01 m/s^2 and turn-on bias 0.02 g),
# and a 1 Hz GPS (velocity noise 0.1 m/s per component) is derived from the INS velocities. The
# reference is the OXTS RTK-aided attitude, which comes from the same unit as the rates: not
# independent truth. KITTI has no magnetometer: GPS course is the only heading aid.
#
# Gyro bias. The paper removes the turn-on bias over a 55 s stationary alignment. None of the three
# drives here starts at rest (the car is already moving in the first sample of each; only
# 2011_10_03_drive_0027 stands still, for about 1 s, near 56 s), so no standstill window exists.
# Without a bias estimate the Euler filters (no bias state) face the full 3 deg/s bias, which their slow
# tilt aid (q = 0.0011 rad^2/s^2 against R = 0.9 rad^2) turns into tens of degrees of roll and pitch
# error. So the bias is the mean measured rate over a short window while driving: 0 to 20 s. That
# estimate is contaminated by the mean true rate over the window (angle change / 20 s): small on roll
# and pitch, whose angles stay within a few degrees of level on a road, and as large as a turn made in
# the window allows on yaw. benchmarks/accuracy.py measures that contamination per drive from the
# OXTS rates. 20 s is a compromise between that 1/T contamination and leaving most of the drive after
# the window; the shortest drive (2011_09_26_drive_0001, 11 s) ends inside it, so there the bias is
# the running mean over the whole drive. That window is the Euler pair's (no bias state); the
# quaternion filters below take the raw gyro and estimate the bias online, and use the GPS velocity
# for the dynamic acceleration themselves (no centripetal node).
name: kitti
chunk: 1 s
nodes:
  car:
    plugin: kitti_oxts
    params:
      path: ../../shared/data/kitti/2011_09_30_drive_0033_oxts
      inject_errors: true      # Table 1 defaults of the source
      gps_rate: 1 Hz           # the paper's Garmin 35 GPS rate
      seed: 1
  gyro_cal:
    plugin: gyro_bias
    inputs: {gyro: car.gyro, accel: car.accel}
    params: {mode: given, window_start: 0 s, window_end: 20 s}
  accel_cal:
    # a car's lateral acceleration in turns (omega x v, with v along the body x axis of a car that
    # does not skid) would otherwise read as roll; the longitudinal dv/dt is left in, as in the paper
    plugin: centripetal
    inputs: {accel: car.accel, gyro: gyro_cal.gyro, gps: car.gps}
    params: {velocity_from: speed}
  course:
    # below 2 m/s the course of a 0.1 m/s-noise velocity is no heading (the paper's threshold)
    plugin: gps_course
    inputs: {gps: car.gps}
    params: {min_speed: 2 m/s}
  bplpo:
    plugin: bplpo
    inputs: &aided {gyro: gyro_cal.gyro, accel: accel_cal.accel, gps_heading: course.heading}
    params: {mode: recursive}
  ekf:
    plugin: ekf
    inputs: *aided
  mekf_gps:
    # The GPS-aided quaternion filter: the raw gyro (no bias window: the gyro bias is a state, estimated
    # online while driving, observable through gravity and the course as the car turns; prior 3 deg/s,
    # the Table 1 turn-on bias), the raw accelerometer (one gravity update per GPS fix: the interval's
    # mean specific force minus the mean acceleration delta v / T from two fixes, which holds the
    # along-track, centripetal and vertical parts), the GPS course as heading aid above 2 m/s (noise from
    # the speed), no magnetometer. Vehicle parameters chosen by leave-one-drive-out cross-validation over
    # the nine drives in ../shared/data/kitti (benchmarks/loo_sweep.py kitti); the out-of-sample figures
    # are in benchmarks/accuracy.md. The accelerometer bias is not estimated.
    plugin: mekf
    inputs: &gps_aided {gyro: car.gyro, accel: car.accel, gps: car.gps}
    params: {gyro_bias_sigma0: 3 deg/s, gyro_noise: 0.003, accel_noise: 1.0, accel_dynamic_time: 0.2 s, gps_course_noise: 1 deg}
  bplpo_q_gps:
    plugin: bplpo
    inputs: *gps_aided
    params: {model: quaternion, gyro_bias_sigma0: 3 deg/s, gyro_noise: 0.003, accel_noise: 1.0, accel_dynamic_time: 0.2 s, gps_course_noise: 1 deg}
evaluate:
  # the whole drive, after the bias window closes (empty for the 11 s drive), and after 60 s (the
  # quaternion filters' targets: benchmarks/accuracy.md)
  windows: ["0:", "20:", "60:"]
