"""Simulation of the paper's reference experiment (Keighobadi et al. 2021, section 4 and Table 1).

* :mod:`fusionkit.sim.trajectory`: the true motion of a ground vehicle from smooth profiles with analytic
  derivatives (:class:`~fusionkit.sim.trajectory.Route`, :func:`~fusionkit.sim.trajectory.evaluate`,
  the presets ``test1`` and ``test2``).
* :mod:`fusionkit.sim.sensors`: the error models of the IMU, magnetometer and GPS, and the overlapping
  Allan deviation.

The source plugin that puts them together is :class:`fusionkit.sources.sim_vehicle.SimVehicle`.
"""
