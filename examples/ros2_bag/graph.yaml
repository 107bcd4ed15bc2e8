# A ROS 2 bag through an estimator: `python examples/ros2_bag/make_bag.py` writes drive.mcap beside
# this file, then `fusionkit run examples/ros2_bag/graph.yaml -o runs/ros2_bag.mcap`, and
# `fusionkit log export runs/ros2_bag.mcap --ros2 -o runs/ros2_bag_attitude.mcap` gives the estimate
# back as geometry_msgs/QuaternionStamped (base_link FLU relative to ENU "map").
name: ros2_bag
chunk: 1 s
nodes:
  bag:
    plugin: ros2
    params: {path: drive.mcap}   # topics found by type: /imu/data, /imu/mag, /gps/vel
  mag_heading:
    plugin: tilt_heading
    inputs: {mag: bag.mag, accel: bag.accel}
    params: {tilt_from: accel}
  ekf:
    plugin: ekf
    inputs: {gyro: bag.gyro, accel: bag.accel, mag_heading: mag_heading.heading}
