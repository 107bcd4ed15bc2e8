# yaml-language-server: $schema=fusionkit.schema.json
# A PX4 flight-controller log (github PX4/pyulog test data, sample.ulg, 69 s): sensor_combined at about
# 248 Hz and its magnetometer at about 144 Hz, no GPS. The reference is the autopilot's own attitude
# estimate (vehicle_attitude), not ground truth: the errors below are disagreements with it.
# The log is a hand-held motion: at rest for about 2 s, moved briskly (up to about 190 deg/s) until
# about 7 s, then at rest again to the end.
name: px4
chunk: 1 s
nodes:
  px4:
    plugin: ulog
    params: {path: ../../shared/data/px4/sample.ulg}
  gyro_cal:
    # the initial rest: the first gyro sample is about 0.11 s after the log's start, the motion starts
    # after 2.3 s; 0.2 to 2 s is inside the rest
    plugin: gyro_bias
    inputs: {gyro: px4.gyro, accel: px4.accel}
    params: {mode: given, window_start: 0.2 s, window_end: 2 s}
  mag_heading:
    # No mag_ellipsoid: the log's CAL_MAG0_XOFF/YOFF/ZOFF are set (a calibration was made; PX4 applies
    # it before sensor_combined), |m| stays within about 45 to 51 uT before, during and after the
    # motion, and the motion (about 5 s) is too short for a 3-D ellipsoid fit ahead of the rest.
    # Declination 0: the log's parameter ATT_MAG_DECL is 0 and there is no GPS to look one up from.
    plugin: tilt_heading
    inputs: {mag: px4.mag, accel: px4.accel}
    params: {tilt_from: accel, declination: 0 deg}
  bplpo:
    plugin: bplpo
    inputs: &aided {gyro: gyro_cal.gyro, accel: px4.accel, mag_heading: mag_heading.heading}
    params: {mode: recursive}
  ekf:
    plugin: ekf
    inputs: *aided
# no evaluate section: the whole log
