"""Built-in estimators, registered through the ``fusionkit`` entry point like any third-party plugin."""

from ..hookspec import hookimpl


@hookimpl
def fusionkit_estimators():
    # bplpo is one node over two models: the paper's Euler angles and the quaternion with bias states
    from .bplpo_node import Bplpo
    from .ekf import EKFEstimator
    from .mekf import Mekf

    return [Bplpo, EKFEstimator, Mekf]
