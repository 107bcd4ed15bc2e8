"""Built-in estimators, registered through the ``fusionkit`` entry point like any third-party plugin."""

from ..hookspec import hookimpl


@hookimpl
def fusionkit_estimators():
    from .bplpo import BPLPOEstimator
    from .bplpo_quaternion import QuaternionBplpo
    from .ekf import EKFEstimator
    from .mekf import Mekf

    return [BPLPOEstimator, EKFEstimator, Mekf, QuaternionBplpo]
