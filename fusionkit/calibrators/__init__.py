"""Built-in calibrators, registered through the ``fusionkit`` entry point like any third-party plugin.

- ``gyro_bias``: gyro bias from a given or detected stationary period.
- ``mag_ellipsoid``: magnetometer hard and soft iron by an ellipsoid fit.
- ``tilt_heading``: tilt-compensated magnetometer heading (paper Eq. 10 to 12).
- ``heading_swing``: five-term heading swing table against GPS course (paper Eq. 13 to 15).
- ``centripetal``: removes omega x v from the accelerometer.
- ``gps_course``: GPS course as a heading aid above a minimum speed.

Each calibrator's fitted values can be saved and loaded (params ``save``, ``load``; see ``_persist``).
"""

from ..hookspec import hookimpl


@hookimpl
def fusionkit_calibrators():
    # imported here, not at module import, so that listing plugins stays cheap
    from .centripetal import Centripetal
    from .gps_course import GpsCourse
    from .gyro_bias import GyroBias
    from .heading_swing import HeadingSwing
    from .mag_ellipsoid import MagEllipsoid
    from .tilt_heading import TiltHeading

    return [GyroBias, MagEllipsoid, TiltHeading, HeadingSwing, Centripetal, GpsCourse]
