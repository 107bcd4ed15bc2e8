# yaml-language-server: $schema=fusionkit.schema.json
# One BROAD trial (Laidig et al., Data 6(7):72, 2021) with the estimators that suit it: fusionkit's
# quaternion filters (mekf; bplpo with model: quaternion) and, for comparison, the peers vqf, imufusion
# and madgwick, all fed the raw gyro, accelerometer and magnetometer of the source (body FRD, NED).
# The quaternion filters estimate the gyro bias themselves (at rest and in motion), weigh the
# magnetometer by how well its norm and dip match the learnt field (no hard rejection), and keep
# magnetic errors out of roll and pitch. Their defaults were chosen by leave-one-trial-out
# cross-validation over the BROAD trials in ../shared/data/broad and a simulated tumbling body
# (benchmarks/loo_sweep.py); the out-of-sample figures, beside vqf in the same run, are in
# benchmarks/broad_quaternion.md. The paper's Euler pair (configs/broad.yaml) is singular at pitch
# +-90 deg, which BROAD's rotation trials pass through.
#
#   fusionkit run configs/broad_quaternion.yaml --eval
#   fusionkit run configs/broad_quaternion.yaml --set imu.path=../../shared/data/broad/32_disturbed_attached_magnet_1cm.hdf5 --eval
name: broad_quaternion
chunk: 1 s
nodes:
  imu:
    plugin: broad
    params: {path: ../../shared/data/broad/01_undisturbed_slow_rotation_A.mat}
  mekf:
    plugin: mekf
    inputs: &raw {gyro: imu.gyro, accel: imu.accel, mag: imu.mag}
  bplpo_q:
    plugin: bplpo
    inputs: *raw
    params: {model: quaternion}
  vqf:
    plugin: vqf
    inputs: *raw
  imufusion:
    plugin: imufusion
    inputs: *raw
  madgwick:
    plugin: madgwick
    inputs: *raw
# no evaluate section: the whole trial; the BROAD metric applies the movement mask itself
