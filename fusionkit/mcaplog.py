"""Kept so that plugins and scripts written against the first stage logger still import it: see :mod:`fusionkit.log`."""

from .log import *  # noqa: F401,F403
from .log import __all__  # noqa: F401
