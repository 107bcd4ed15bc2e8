"""Units: the canonical ones, and conversions into them.

Inside fusionkit every quantity is in a canonical unit (rad, rad/s, m/s^2, uT, s, m, m/s, Hz). A config
may give a quantity as a plain number, which is taken in the canonical unit, or as a string
``"<number> <unit>"`` (``"0.05 deg/s"``, ``"5 s"``, ``"0.5 gauss"``), which is converted. A unit of the
wrong dimension is refused with a message that lists what is allowed.
"""

from __future__ import annotations

import math
import re

STANDARD_GRAVITY = 9.80665  # m/s^2, the conventional value used to convert "g"

_DEG = math.pi / 180.0

# unit -> (canonical unit, factor): value_canonical = value * factor
_TABLE: dict[str, tuple[str, float]] = {
    # angle
    "rad": ("rad", 1.0),
    "deg": ("rad", _DEG),
    "mrad": ("rad", 1e-3),
    # angular rate
    "rad/s": ("rad/s", 1.0),
    "deg/s": ("rad/s", _DEG),
    "deg/h": ("rad/s", _DEG / 3600.0),
    "rpm": ("rad/s", 2 * math.pi / 60.0),
    # angular rate noise density and angle random walk
    "rad/s/sqrt(Hz)": ("rad/s/sqrt(Hz)", 1.0),
    "deg/s/sqrt(Hz)": ("rad/s/sqrt(Hz)", _DEG),
    "deg/sqrt(h)": ("rad/s/sqrt(Hz)", _DEG / 60.0),
    # specific force
    "m/s^2": ("m/s^2", 1.0),
    "g": ("m/s^2", STANDARD_GRAVITY),
    "mg": ("m/s^2", 1e-3 * STANDARD_GRAVITY),
    "m/s^2/sqrt(Hz)": ("m/s^2/sqrt(Hz)", 1.0),
    "mg/sqrt(Hz)": ("m/s^2/sqrt(Hz)", 1e-3 * STANDARD_GRAVITY),
    # magnetic flux density
    "uT": ("uT", 1.0),
    "nT": ("uT", 1e-3),
    "mT": ("uT", 1e3),
    "T": ("uT", 1e6),
    "gauss": ("uT", 100.0),
    "G": ("uT", 100.0),
    "mG": ("uT", 0.1),
    # time, frequency
    "s": ("s", 1.0),
    "ms": ("s", 1e-3),
    "us": ("s", 1e-6),
    "min": ("s", 60.0),
    "h": ("s", 3600.0),
    "sqrt(s)": ("sqrt(s)", 1.0),  # a relative error held over a time: gyro_scale_noise
    "Hz": ("Hz", 1.0),
    "kHz": ("Hz", 1e3),
    # length, speed
    "m": ("m", 1.0),
    "km": ("m", 1e3),
    "cm": ("m", 1e-2),
    "m/s": ("m/s", 1.0),
    "km/h": ("m/s", 1 / 3.6),
    "kn": ("m/s", 1852 / 3600.0),
    # covariances (squared units)
    "rad^2": ("rad^2", 1.0),
    "deg^2": ("rad^2", _DEG**2),
    "rad^2/s^2": ("rad^2/s^2", 1.0),
    "(rad/s)^2": ("rad^2/s^2", 1.0),
    "(deg/s)^2": ("rad^2/s^2", _DEG**2),
    "(m/s^2)^2": ("(m/s^2)^2", 1.0),
    "uT^2": ("uT^2", 1.0),
    # dimensionless
    "": ("", 1.0),
    "1": ("", 1.0),
    "%": ("", 1e-2),
    "ppm": ("", 1e-6),
}

CANONICAL_UNITS = frozenset(c for c, _ in _TABLE.values())

_QUANTITY = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(.*?)\s*$")


class UnitError(ValueError):
    """A unit that is unknown, or of the wrong dimension for the quantity."""


def units_for(canonical: str) -> list[str]:
    """Every unit that converts into ``canonical``."""
    return [u for u, (c, _) in _TABLE.items() if c == canonical and u]


def factor(unit: str, canonical: str) -> float:
    """The factor that takes a value in ``unit`` to ``canonical``; UnitError if they do not match."""
    if unit not in _TABLE:
        raise UnitError(
            f"unknown unit {unit!r}; for {canonical or 'a dimensionless value'} use one of: "
            f"{', '.join(units_for(canonical)) or '(no unit)'}"
        )
    target, f = _TABLE[unit]
    if target != canonical:
        raise UnitError(
            f"unit {unit!r} is a {target or 'dimensionless'} unit, but a value in "
            f"{canonical or 'no unit'} is needed; allowed: {', '.join(units_for(canonical)) or '(no unit)'}"
        )
    return f


def convert(value: float, unit: str, canonical: str) -> float:
    """``value`` given in ``unit``, expressed in ``canonical``."""
    return value * factor(unit, canonical)


def parse_quantity(value: object, canonical: str) -> float:
    """A number (taken in ``canonical``) or a ``"<number> <unit>"`` string, converted to ``canonical``."""
    if isinstance(value, bool):
        raise UnitError(f"expected a number in {canonical or 'no unit'}, got the boolean {value!r}")
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str):
        m = _QUANTITY.match(value)
        if m is None:
            raise UnitError(
                f"cannot read {value!r} as a quantity; write a number, or '<number> <unit>' "
                f"such as '1.5 {(units_for(canonical) or [''])[0]}'"
            )
        return convert(float(m.group(1)), m.group(2), canonical)
    raise UnitError(f"expected a number in {canonical or 'no unit'} or a '<number> <unit>' string, got {value!r}")
