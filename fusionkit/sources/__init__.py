"""Built-in sources, registered through the ``fusionkit`` entry point like any third-party plugin."""

from ..hookspec import hookimpl


@hookimpl
def fusionkit_sources():
    # Imported when the hook is called, so that a plugin listing does not pay for h5py or pyulog.
    from .mcap_replay import McapSource
    from .sim_handheld import SimHandheld
    from .sim_vehicle import SimVehicle
    from .broad import BroadSource
    from .csv_source import CsvSource
    from .kitti import KittiOxtsSource
    from .ulog import ULogSource
    from .nmea import NmeaSource
    from .ros2_bag import Ros2BagSource
    from .serial_source import SerialSource, UdpSource

    return [
        McapSource,
        SimVehicle,
        SimHandheld,
        CsvSource,
        BroadSource,
        KittiOxtsSource,
        ULogSource,
        Ros2BagSource,
        SerialSource,
        UdpSource,
        NmeaSource,
    ]
