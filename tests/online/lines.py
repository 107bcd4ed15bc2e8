"""Lines as devices send them: an IMU board's text protocol and a GPS receiver's NMEA 0183 sentences."""

from __future__ import annotations

import math
from functools import reduce

IMU_FIELDS = "t_ms,gx,gy,gz,ax,ay,az,mx,my,mz"
IMU_PARAMS = {
    "fields": IMU_FIELDS,
    "columns": {"t": "t_ms", "gyro": ["gx", "gy", "gz"], "accel": ["ax", "ay", "az"], "mag": ["mx", "my", "mz"]},
    "units": {"t": "ms", "gyro": "deg/s", "accel": "g", "mag": "gauss"},
}
GYRO_DEG_S = (0.5, -0.25, 1.0)


def imu_lines(rate: float = 100.0, n: int = 100_000, with_time: bool = True, mag_every: int = 4):
    """A board at rest, level, FRD axes: gyro GYRO_DEG_S deg/s, specific force (0, 0, -1) g, the field
    (0.2, 0, 0.4) gauss on every ``mag_every``-th line (the others leave the mag fields empty)."""
    for k in range(n):
        mag = "0.2,0.0,0.4" if k % mag_every == 0 else ",,"
        t = f"{1000.0 * k / rate:.3f}," if with_time else ""
        yield f"{t}{GYRO_DEG_S[0]},{GYRO_DEG_S[1]},{GYRO_DEG_S[2]},0.0,0.0,-1.0,{mag}\r\n".encode()


def nmea(body: str) -> bytes:
    """``$body*CS`` with the XOR checksum of NMEA 0183 (computed here, not by the parser under test)."""
    cs = reduce(lambda a, c: a ^ ord(c), body, 0)
    return f"${body}*{cs:02X}\r\n".encode()


def hms(t: float) -> str:
    h, rem = divmod(t, 3600.0)
    m, s = divmod(rem, 60.0)
    return f"{int(h):02d}{int(m):02d}{s:05.2f}"


def gps_epochs(
    rate: float = 5.0,
    n: int = 100_000,
    t0: float = 12 * 3600.0 + 34 * 60.0,
    speed_kn: float = 10.0,
    course_deg: float = 30.0,
    quality: int = 1,
):
    """RMC then GGA per fix, at ``rate``; a receiver moving at ``speed_kn`` knots on ``course_deg``."""
    for k in range(n):
        t = hms(t0 + k / rate)
        yield (
            nmea(f"GPRMC,{t},A,4807.038,N,01131.000,E,{speed_kn:.1f},{course_deg:.1f},230394,003.1,W")
            + nmea(f"GPGGA,{t},4807.038,N,01131.000,E,{quality},08,0.9,545.4,M,46.9,M,,")
        )


KNOT = 1852.0 / 3600.0


def expected_velocity(speed_kn: float, course_deg: float) -> tuple[float, float, float]:
    c = math.radians(course_deg)
    v = speed_kn * KNOT
    return v, v * math.cos(c), v * math.sin(c)
