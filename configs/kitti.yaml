# yaml-language-server: $schema=fusionkit.schema.json
# The paper's scenario (Keighobadi et al. 2021, section 4) on a real car: KITTI raw OXTS drive
# 2011_09_30_drive_0033 (165 s, 10 Hz, Karlsruhe). The OXTS unit's own rates and specific force get the
# paper's Table 1 MEMS errors (inject_errors: white gyro noise 0.05 deg/s/sqrt(Hz), turn-on gyro bias
# 3 deg/s 1-sigma, bias instability 0.01 deg/s, accelerometer noise 0.01 m/s^2 and turn-on bias 0.02 g),
# and a 1 Hz GPS (velocity noise 0.1 m/s per component) is derived from the INS velocities. The
# reference is the OXTS RTK-aided attitude, which comes from the same unit as the rates: not
# independent truth. KITTI has no magnetometer: GPS course is the only heading aid.
#
# Gyro bias. The paper removes the turn-on bias over a 55 s stationary alignment. Of the nine drives here
# only 2011_09_26_drive_0101 starts at rest (8 s); the others are moving in their first sample.
# The quaternion filters (mekf_gps, bplpo_q_gps) need none: the bias is a state, estimated online from
# gravity and the course while the car drives, and measured at every standstill a GPS fix confirms.
# The paper's Euler pair (bplpo, ekf) has no bias state: it needs the bias from a standstill, so
# gyro_cal detects one (gyro and accelerometer spread over 1 s, GPS speed at most 0.5 m/s) and freezes
# the mean rate there. It finds one on 2011_09_26_drive_0101, 2011_09_29_drive_0071, 2011_09_30_drive_0027
# and 0034; none on 2011_09_26_drive_0001, 2011_09_30_drive_0020, 0033 (below), 2011_10_03_drive_0027 (its
# stop lasts about 1 s, the length of the detection window) and 0042 (seed 1, 2026-12-16). Until the first standstill, and on
# a drive without one, the Euler pair runs on the raw gyro with the full turn-on bias (3 deg/s 1 sigma),
# which its slow tilt aid turns into tens of degrees of roll and pitch error, and the gyro_bias
# calibrator warns "no gyro bias was estimated". A fixed window while driving (the former
# 0 to 20 s) took the turns made in it for bias (4.5 to 6 deg/s on yaw) and is now refused by the
# calibrator's motion check. Use the quaternion filters on such drives.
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
    # the Euler pair's bias: the first GPS-confirmed standstill (module docstring of gyro_bias)
    plugin: gyro_bias
    inputs: {gyro: car.gyro, accel: car.accel, gps: car.gps}
    params: {mode: detect, detect_window: 1 s, max_speed: 0.5 m/s}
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
    # online while driving, observable through gravity and the course as the car turns, and measured at
    # each standstill a GPS fix confirms; prior 3 deg/s, the Table 1 turn-on bias), the raw accelerometer
    # (one gravity update per GPS fix: the interval's mean specific force minus the mean acceleration
    # delta v / T from two fixes, which holds the along-track, centripetal and vertical parts; in an
    # outage the turn's centripetal acceleration, gyro rate times the speed dead-reckoned from the last fix, is
    # removed before the per-sample update, whose noise grows with that speed's sigma), the GPS course as heading aid (a course 180 deg off the heading within 5 sigma, as a reversing
    # car reports, is rejected: gps_course_gate 25), no magnetometer. The accelerometer bias is estimated (three
    # body-fixed states from the first GPS record on, prior accel_bias_sigma0 0.02 g, Table 1's turn-on bias
    # at 1 sigma, not swept): observable through the per-fix gravity while the car turns, which rotates a
    # body-fixed error against the tilt; in an outage it is only considered. bplpo_q_gps has no such states.
    # Parameters: rest_gyro_threshold 0.5 deg/s, 4.5 sigma of Table 1's gyro white noise at 10 Hz (a
    # standing car has no hand tremor, and one that pulls away into a turn leaves rest at once); the rest
    # chosen by leave-one-drive-out cross-validation over the nine drives in ../shared/data/kitti
    # (benchmarks/loo_sweep.py kitti; the out-of-sample figures are in benchmarks/accuracy.md section 5),
    # the best point on all scored drives (2026-12-25 11:58 run: 7 of the 8 folds chose it, 1 course noise 1 deg,
    # 1.46 deg of score on all): gyro_noise 0.001 rad/s/sqrt(Hz)
    # (Table 1's white gyro noise: a car's rates are small, so are its scale-factor errors) with accel_noise
    # 0.5 (a tilt time constant of (0.5 / g) / 0.001 = 51 s, which averages a car's braking and cornering; with
    # the accelerometer bias estimated the tilt need not chase the bias's body-fixed error after each turn),
    # gps_course_noise 3 deg (sideslip and mounting, the upper end of 1 to 3 deg), gps_min_speed 0.5 m/s (5 sigma of the 0.1 m/s velocity noise: the course's own noise, 0.1 / v,
    # is in its variance, so slow fixes count, weakly), gps_lever_arm -0.5 m (the measured velocity's point
    # half a metre behind the rear axle: its course leads the heading by r * 0.5 / v in turns),
    # accel_dynamic_time 0.2 s (in an outage the car's sustained braking and cornering stay in the low-passed
    # specific force: its magnitude error down-weights it; every fold chose 0.2 over the handheld 0 when swept),
    # gyro_scale_noise 0 (a car turns at a fraction of a rad/s: the handheld rate-proportional part is not needed,
    # and the KITTI grid was swept without it), gyro_gap_noise 0.35 rad/s/sqrt(s) (20 deg/s/sqrt(s), fixed, not
    # swept: over a stretch of lost packets a car's rate may go wherever a driver takes it, from straight into a
    # 30 deg/s turn within about 2 s), gps_velocity_correlation_time 5 s (in the grid since the 2026-12-25 11:58 run: every
    # fold chose it over 0: the GPS velocity error lasts seconds (a receiver's tracking loops and navigation filter,
    # multipath; KITTI's "GPS" is the INS's velocity), so fixes within it count as about one, which matters at a
    # crawl, where the course is mostly velocity noise). The gap model acts on gaps in the gyro stream: section 5 ran the source
    # with interpolated_rows: drop; this config keeps the rows as published (car, above: the paper's Euler
    # pair of section 2 was measured so), where the filters take KITTI's interpolated rates as measured ones.
    plugin: mekf
    inputs: &gps_aided {gyro: car.gyro, accel: car.accel, gps: car.gps}
    params: {gyro_bias_sigma0: 3 deg/s, rest_gyro_threshold: 0.5 deg/s, gyro_noise: 0.001,
             accel_noise: 0.5, gps_course_noise: 3 deg, gps_min_speed: 0.5 m/s, gps_lever_arm: -0.5 m,
             accel_dynamic_time: 0.2 s, accel_bias_sigma0: 0.02 g, gyro_scale_noise: 0, gyro_gap_noise: 0.35,
             gps_velocity_correlation_time: 5 s}
  bplpo_q_gps:
    plugin: bplpo
    inputs: *gps_aided
    params: {model: quaternion, gyro_bias_sigma0: 3 deg/s, rest_gyro_threshold: 0.5 deg/s, gyro_noise: 0.001,
             accel_noise: 0.5, gps_course_noise: 3 deg, gps_min_speed: 0.5 m/s, gps_lever_arm: -0.5 m,
             accel_dynamic_time: 0.2 s, gyro_scale_noise: 0, gyro_gap_noise: 0.35,
             gps_velocity_correlation_time: 5 s}
evaluate:
  # the whole drive, and after 60 s (the quaternion filters' targets: benchmarks/accuracy.md section 5;
  # empty for the 11 s drive)
  windows: ["0:", "60:"]
