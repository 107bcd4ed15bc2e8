"""Built-in calibrators, registered through the ``fusionkit`` entry point like any third-party plugin.

- ``gyro_bias``: gyro bias from a given or detected stationary period.
- ``mag_ellipsoid``: magnetometer hard and soft iron by an ellipsoid fit.
- ``tilt_heading``: tilt-compensated magnetometer heading (paper Eq. 10 to 12).
- ``heading_swing``: five-term heading swing table against GPS course (paper Eq. 13 to 15).
- ``centripetal``: removes omega x v from the accelerometer.
- ``gps_course``: GPS course as a heading aid above a minimum speed.

Each calibrator's fitted values can be saved and loaded (params ``save``, ``load``; see ``_persist``).
"""

from ..hookspec import hookimpl, load_manifest

# plugin name -> "module:class", in listing order (see fusionkit.sources.LAZY_PLUGINS)
LAZY_PLUGINS = (
    "calibrator",
    {
        "gyro_bias": "fusionkit.calibrators.gyro_bias:GyroBias",
        "mag_ellipsoid": "fusionkit.calibrators.mag_ellipsoid:MagEllipsoid",
        "tilt_heading": "fusionkit.calibrators.tilt_heading:TiltHeading",
        "heading_swing": "fusionkit.calibrators.heading_swing:HeadingSwing",
        "centripetal": "fusionkit.calibrators.centripetal:Centripetal",
        "gps_course": "fusionkit.calibrators.gps_course:GpsCourse",
    },
)


@hookimpl
def fusionkit_calibrators():
    # imported here, not at module import, so that listing plugins stays cheap
    return load_manifest(LAZY_PLUGINS[1])
