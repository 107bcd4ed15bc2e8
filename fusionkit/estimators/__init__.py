"""Built-in estimators, registered through the ``fusionkit`` entry point like any third-party plugin."""

from ..hookspec import hookimpl, load_manifest

# plugin name -> "module:class", in listing order (see fusionkit.sources.LAZY_PLUGINS); bplpo is one node
# over two models: the paper's Euler angles and the quaternion with bias states
LAZY_PLUGINS = (
    "estimator",
    {
        "bplpo": "fusionkit.estimators.bplpo_node:Bplpo",
        "ekf": "fusionkit.estimators.ekf:EKFEstimator",
        "mekf": "fusionkit.estimators.mekf:Mekf",
    },
)


@hookimpl
def fusionkit_estimators():
    return load_manifest(LAZY_PLUGINS[1])
