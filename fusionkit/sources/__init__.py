"""Built-in sources, registered through the ``fusionkit`` entry point like any third-party plugin."""

from ..hookspec import hookimpl, load_manifest

# plugin name -> "module:class", in listing order. The hook imports them all; a run (Registry.load(lazy=True))
# imports only the ones its graph names, so that it does not pay for the others' modules.
LAZY_PLUGINS = (
    "source",
    {
        "mcap": "fusionkit.sources.mcap_replay:McapSource",
        "sim_vehicle": "fusionkit.sources.sim_vehicle:SimVehicle",
        "sim_handheld": "fusionkit.sources.sim_handheld:SimHandheld",
        "csv": "fusionkit.sources.csv_source:CsvSource",
        "broad": "fusionkit.sources.broad:BroadSource",
        "kitti_oxts": "fusionkit.sources.kitti:KittiOxtsSource",
        "ulog": "fusionkit.sources.ulog:ULogSource",
        "ros2": "fusionkit.sources.ros2_bag:Ros2BagSource",
        "serial": "fusionkit.sources.serial_source:SerialSource",
        "udp": "fusionkit.sources.serial_source:UdpSource",
        "nmea": "fusionkit.sources.nmea:NmeaSource",
    },
)


@hookimpl
def fusionkit_sources():
    # Imported when the hook is called, so that a plugin listing does not pay for h5py or pyulog.
    return load_manifest(LAZY_PLUGINS[1])
