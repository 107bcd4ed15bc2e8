# yaml-language-server: $schema=fusionkit.schema.json
# The paper's online setup (Keighobadi et al. 2021, section 4): an IMU board at 50 Hz and a Garmin 35
# GPS receiver (NMEA 0183 at 1 Hz) on serial ports, the calibrations of the reference experiment, the
# BPLPO and its EKF comparator, every stage logged and watched live:
#
#   fusionkit run configs/online.yaml --realtime --live        # then Foxglove: Open connection, ws://127.0.0.1:8765
#
# Wire the board and the receiver as docs/online.md says; set the ports here or with
#   --set imu.port=/dev/ttyUSB0 --set gps.port=/dev/ttyUSB1
# Keep the vehicle still for the first 20 s (the gyro bias is the mean of that window, as the paper's
# alignment). Ctrl-C ends the run; the log is closed and readable.
name: online
nodes:
  imu:
    # one text line per sample: board time in ms, rate in deg/s, specific force in g, field in uT,
    # axes forward-right-down (see docs/online.md for other boards)
    plugin: serial
    params:
      port: /dev/ttyUSB0
      baudrate: 115200
      fields: "t_ms,gx,gy,gz,ax,ay,az,mx,my,mz"
      columns: {t: t_ms, gyro: [gx, gy, gz], accel: [ax, ay, az], mag: [mx, my, mz]}
      units: {t: ms, gyro: deg/s, accel: g, mag: uT}
      body_frame: FRD
      stall_timeout: 0.5 s
  gps:
    plugin: nmea
    params: {port: /dev/ttyUSB1, baudrate: 4800, stall_timeout: 3 s}
  gyro_cal:
    plugin: gyro_bias
    inputs: {gyro: imu.gyro, accel: imu.accel}
    params: {mode: given, window_start: 0 s, window_end: 20 s}
  accel_cal:
    plugin: centripetal
    inputs: {accel: imu.accel, gyro: gyro_cal.gyro, gps: gps.gps}
  mag_heading:
    plugin: tilt_heading
    inputs: {mag: imu.mag, accel: accel_cal.accel}
  swing:
    # the five-term swing table, fitted against GPS course over the first 240 s of driving
    plugin: heading_swing
    inputs: {heading: mag_heading.heading, gps: gps.gps}
    params: {window: 240 s}
  course:
    plugin: gps_course
    inputs: {gps: gps.gps}
    params: {min_speed: 2 m/s}
  bplpo:
    plugin: bplpo
    inputs: &aided {gyro: gyro_cal.gyro, accel: accel_cal.accel, gps_heading: course.heading,
                    mag_heading: swing.heading}
    params: {mode: recursive, backend: auto}
  ekf:
    plugin: ekf
    inputs: *aided
    params: {backend: auto}
