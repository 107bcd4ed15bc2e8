"""The pitch-guard warning states the guard's limit and the reported pitch without contradicting itself."""

import math
import re

from fusionkit.estimators._euler_common import pitch_guard_message
from fusionkit.models.ahrs import COS_PITCH_MIN


def test_message_states_the_limit_and_the_pitch_after_the_step():
    # the case of the bug report: the step's correction moved pitch back to 86.15 deg
    msg = pitch_guard_message("ekf", math.radians(86.15), COS_PITCH_MIN)
    limit = math.degrees(math.acos(COS_PITCH_MIN))  # 89.427 deg
    assert f"|pitch| > {limit:.2f} deg" in msg and "89.43" in msg
    assert f"within {90 - limit:.2f} deg of +-90 deg" in msg
    assert "|pitch| after the step: 86.15 deg" in msg
    # no sentence claims that the reported value exceeds the limit
    assert not re.search(r"86\.15 deg\s+exceeds", msg) and "exceeds" not in msg
    assert "singular" in msg  # the estimators' tests count the warning by this word
