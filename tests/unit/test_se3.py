"""SE(3) helpers: the vectorised pose of pybullet's (position, xyzw quaternion) against scipy's."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.geometry.se3 import T_from_pq_xyzw


def test_batch_poses_match_scipy_to_machine_precision_one_or_many():
    rng = np.random.default_rng(3)
    q = Rotation.random(50, random_state=4).as_quat()          # xyzw, as pybullet gives them
    p = rng.normal(size=(50, 3))
    T = T_from_pq_xyzw(p, q)
    assert T.shape == (50, 4, 4)
    assert np.abs(T[:, :3, :3] - Rotation.from_quat(q).as_matrix()).max() < 1e-12
    assert np.array_equal(T[:, :3, 3], p) and np.array_equal(T[:, 3], np.tile([0, 0, 0, 1.0], (50, 1)))
    one = T_from_pq_xyzw(p[7], q[7] * 3.0)                     # a quaternion off unit length is normalised
    assert one.shape == (4, 4) and np.abs(one - T[7]).max() < 1e-12


def test_a_quaternion_of_the_wrong_length_is_refused():
    with pytest.raises(ValueError):
        T_from_pq_xyzw([0, 0, 0], [0, 0, 1])
