"""Built-in sinks, registered through the ``fusionkit`` entry point like any third-party plugin."""

from ..hookspec import hookimpl, load_manifest

# plugin name -> "module:class" (see fusionkit.sources.LAZY_PLUGINS)
LAZY_PLUGINS = ("sink", {"csv_sink": "fusionkit.sinks.csv_sink:CsvSink"})


@hookimpl
def fusionkit_sinks():
    return load_manifest(LAZY_PLUGINS[1])
