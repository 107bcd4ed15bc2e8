"""Built-in sinks, registered through the ``fusionkit`` entry point like any third-party plugin."""

from ..hookspec import hookimpl


@hookimpl
def fusionkit_sinks():
    from .csv_sink import CsvSink

    return [CsvSink]
