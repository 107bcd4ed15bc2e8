"""Simulation: the paper's reference experiment (Keighobadi et al. 2021, section 4 and Table 1), and a handheld
IMU with BROAD's disturbances.

* :mod:`fusionkit.sim.trajectory`: the true motion of a ground vehicle from smooth profiles with analytic
  derivatives (:class:`~fusionkit.sim.trajectory.Route`, :func:`~fusionkit.sim.trajectory.evaluate`,
  the presets ``test1``, ``test2`` and ``moving_start``).
* :mod:`fusionkit.sim.sensors`: the error models of the IMU, magnetometer and GPS, and the overlapping
  Allan deviation.
* :mod:`fusionkit.sim.handheld`: the true motion of a handheld IMU through every attitude (preset
  ``all_attitudes``), with taps and vibration as part of the motion.
* :mod:`fusionkit.sim.disturbances`: the physics of BROAD's disturbance kinds (dipole fields, tap and
  vibration profiles).

The source plugins that put them together are :class:`fusionkit.sources.sim_vehicle.SimVehicle` and
:class:`fusionkit.sources.sim_handheld.SimHandheld`.
"""
