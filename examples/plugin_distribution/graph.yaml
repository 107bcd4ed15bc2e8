# The example plugin beside the EKF on 60 s of the simulated vehicle (the plugin must be installed).
# Once the plugin is installed, `fusionkit schema -o fusionkit.schema.json` writes a schema that knows it
# (for editors: first line `# yaml-language-server: $schema=fusionkit.schema.json`).
name: gyro_integrator
nodes:
  sim:
    plugin: sim_vehicle
    params: {preset: test1, seed: 1, duration: 60 s}
  dead_reckoning:
    plugin: gyro_integrator
    inputs: {gyro: sim.gyro}
  ekf:
    plugin: ekf
    inputs: {gyro: sim.gyro, accel: sim.accel}
