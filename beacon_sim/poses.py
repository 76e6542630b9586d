# Copyright 2026 The beacon_localization authors
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""
The pose covariance convention of the whole suite (ROS-free, shared by the node, bag replay and the tests).

Poses are planar, in the floor-plan frame (REP-103 metres, REP-105 ``map``). A ``PoseWithCovarianceStamped``
covariance is the row-major 6 x 6 over (x, y, z, roll, pitch, yaw): the estimator's 2 x 2 in the x/y block and
``UNOBSERVED_VARIANCE`` on the diagonal of every axis it does not estimate (z, roll, pitch and, from RSS, yaw), so
robot_localization and Nav2 give those axes no weight.
"""
from __future__ import annotations

import numpy as np

UNOBSERVED_VARIANCE = 1e6


def pose_covariance(covariance_xy, *, yaw_variance: float = UNOBSERVED_VARIANCE,
                    planar_variance: float = UNOBSERVED_VARIANCE) -> np.ndarray:
    """
    Return the (36,) row-major 6 x 6 pose covariance.

    It holds ``covariance_xy`` (2, 2), ``yaw_variance`` on yaw, ``planar_variance`` on z, roll and pitch (0 where a
    planar robot knows them, e.g. odometry).
    """
    cov = np.zeros((6, 6))
    cov[:2, :2] = np.asarray(covariance_xy, dtype=float).reshape(2, 2)
    cov[2, 2] = cov[3, 3] = cov[4, 4] = planar_variance
    cov[5, 5] = yaw_variance
    return cov.reshape(-1)
