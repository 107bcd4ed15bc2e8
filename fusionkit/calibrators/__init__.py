"""Built-in calibrators, registered through the ``fusionkit`` entry point like any third-party plugin."""

from ..hookspec import hookimpl


@hookimpl
def fusionkit_calibrators():
    return []
