"""Built-in estimators, registered through the ``fusionkit`` entry point like any third-party plugin."""

from ..hookspec import hookimpl


@hookimpl
def fusionkit_estimators():
    from .bplpo import BPLPOEstimator
    from .ekf import EKFEstimator

    return [BPLPOEstimator, EKFEstimator]
