"""fusionkit-peers: VQF, Fusion (imufusion) and Madgwick (ahrs) as fusionkit estimators.

Each wrapper takes fusionkit's canonical streams (body FRD, rad/s, m/s^2, uT, s) and returns the attitude
of the body FRD frame relative to NED, whatever frame the wrapped library works in; see
:mod:`fusionkit_peers.estimators`.
"""

from .estimators import ImufusionEstimator, MadgwickEstimator, VqfEstimator

__all__ = ["ImufusionEstimator", "MadgwickEstimator", "VqfEstimator"]
