"""Tag-visibility and pose-error evaluation against truth."""
from __future__ import annotations

import numpy as np

from stages.evaluate_landmark import pose_errors, tag_visibility
from stages.geometry import make_T, so3_exp

CORNERS = np.array([[-0.15, 0.15, 0], [0.15, 0.15, 0], [0.15, -0.15, 0], [-0.15, -0.15, 0]])
K = np.array([[200.0, 0, 160], [0, 200.0, 90], [0, 0, 1]])
R_DOWN = np.diag([1.0, -1.0, -1.0])          # camera z looks down at the tag (world z up)


def _cam(x, y, alt):
    return make_T(R_DOWN, np.array([x, y, alt]))


def test_visibility_and_size():
    T = np.stack([_cam(0, 0, 2.0), _cam(0, 0, 1.0), _cam(3.0, 0, 2.0), make_T(np.eye(3), np.array([0, 0, 2.0]))])  # looks up: tag behind
    v = tag_visibility(T, K, 320, 180, CORNERS)
    assert v.fully_visible.tolist() == [True, True, False, False]
    assert np.isclose(v.size_px[0], 200 * 0.3 / 2.0) and np.isclose(v.size_px[1], 200 * 0.3 / 1.0)
    # partly outside the frame: corner x = 160 + 200 * (0.75 + 0.15) / 1 > 319
    assert not tag_visibility(_cam(-0.75, 0, 1.0)[None], K, 320, 180, CORNERS).fully_visible[0]


def test_pose_errors_exact():
    T_true = make_T(np.eye(3), np.array([0.1, 0.2, 2.0]))[None]
    T_est = make_T(so3_exp(np.array([0, 0, np.radians(2.0)])), np.array([0.1, 0.23, 2.04]))[None]
    dp, ang = pose_errors(T_est, T_true)
    assert np.isclose(dp[0], 0.05) and np.isclose(ang[0], 2.0)
