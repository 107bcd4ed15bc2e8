"""The fusionkit entry point of fusionkit-peers (group "fusionkit", name "peers")."""

from fusionkit.hookspec import hookimpl


@hookimpl
def fusionkit_estimators():
    # imported here so that listing plugins does not import vqf, imufusion and ahrs
    from .estimators import ImufusionEstimator, MadgwickEstimator, VqfEstimator

    return [VqfEstimator, ImufusionEstimator, MadgwickEstimator]
