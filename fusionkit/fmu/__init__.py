"""FMU export of the fusionkit observers (the C sources are the top-level ``core/`` and ``fmu/``; the
ctypes binding of the core is :mod:`fusionkit.native`).

* :func:`fusionkit.fmu.export.export_fmu`: a native FMI 2.0 or 3.0 co-simulation FMU (C only, no Python
  inside) of the ``ekf`` or ``bplpo`` estimator, or of the quaternion family's ``mekf`` or ``bplpo_quaternion``
  (with the node's gps and mag_heading ports as inputs), with its calibrations.
* :mod:`fusionkit.fmu.variables`: the one description of the FMU's variables, from which
  :mod:`fusionkit.fmu.model_description` renders both model descriptions and the C header.
"""

from __future__ import annotations

__all__ = ["export_fmu"]


def export_fmu(*args, **kwargs):
    """See :func:`fusionkit.fmu.export.export_fmu` (imported lazily: fmpy is needed only to validate)."""
    from .export import export_fmu as _export_fmu

    return _export_fmu(*args, **kwargs)
