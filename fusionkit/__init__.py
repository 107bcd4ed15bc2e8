"""fusionkit: sensor fusion for attitude and heading reference systems.

Canonical conventions everywhere inside fusionkit: navigation frame NED, body frame FRD, angles in rad,
rates in rad/s, specific force in m/s^2, magnetic field in uT, time in s. Sources convert into them at
the edge (see :mod:`fusionkit.frames` and :mod:`fusionkit.units`).
"""

__version__ = "0.1.0"

__all__ = ["__version__", "hookimpl"]


def __getattr__(name: str):
    # the marker a plugin module uses, imported with pluggy on first use (not by `fusionkit --version`)
    if name == "hookimpl":
        from .hookspec import hookimpl

        return hookimpl
    raise AttributeError(f"module 'fusionkit' has no attribute {name!r}")
