"""Mathematics: rotations, hybrid functions, finite-horizon LQ.

* :mod:`fusionkit.math.hybrid`: hybrid functions (block-pulse times Legendre) and their operational
  matrices.
* :mod:`fusionkit.math.lq`: finite-horizon LQ problems and observer gains by hybrid functions (BPLPO),
  with Riccati-ODE references.
"""
