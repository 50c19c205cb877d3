"""Standard-DH forward kinematics and the Barrett WAM table (DESIGN.md facts)."""

import numpy as np
import pytest

from visuomotor_ros.core.kinematics import (
    DHTable, dh_transform, forward_kinematics, link_transforms, WAM_DH, WAM_READY,
    within_limits)


def rot_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def rot_x(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]])


def trans(x, y, z):
    T = np.eye(4)
    T[:3, 3] = x, y, z
    return T


def elementary_fk(q, dh):
    """FK as a product of elementary transforms Rz Tz Tx Rx (independent of dh_transform)."""
    E = trans(0.0, 0.0, dh.base_height)
    for i, qi in enumerate(q):
        E = (E @ rot_z(qi + dh.offset[i]) @ trans(0, 0, dh.d[i]) @ trans(dh.a[i], 0, 0)
             @ rot_x(dh.alpha[i]))
    return E


def test_ready_pose_matches_the_design_facts():
    E = forward_kinematics(WAM_READY)
    x, y, z = E[:3, 3]
    assert x == pytest.approx(0.60, abs=0.01)
    assert z == pytest.approx(0.51, abs=0.01)
    assert y == pytest.approx(0.0, abs=1e-12)
    tool = E[:3, 2]                                     # the flange's z axis
    below = np.degrees(np.arcsin(-tool[2]))
    assert below == pytest.approx(53.0, abs=1.0)
    assert tool[0] > 0.0                                # pointing forward


def test_zero_pose_points_straight_up():
    E = forward_kinematics(np.zeros(7))
    np.testing.assert_allclose(E[:3, 3], [0.0, 0.0, 0.346 + 0.55 + 0.30 + 0.06], atol=1e-12)
    np.testing.assert_allclose(E[:3, 2], [0.0, 0.0, 1.0], atol=1e-12)


def test_fk_equals_the_product_of_elementary_transforms():
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = rng.uniform(WAM_DH.lower, WAM_DH.upper)
        np.testing.assert_allclose(forward_kinematics(q), elementary_fk(q, WAM_DH), atol=1e-12)
        frames = link_transforms(q)
        assert frames.shape == (7, 4, 4)
        np.testing.assert_array_equal(frames[-1], forward_kinematics(q))
    theta, d, a, alpha = 0.3, 0.2, -0.1, 1.1
    np.testing.assert_allclose(dh_transform(theta, d, a, alpha),
                               rot_z(theta) @ trans(0, 0, d) @ trans(a, 0, 0) @ rot_x(alpha),
                               atol=1e-15)


def test_planar_two_link_arm():
    arm = DHTable(a=(0.5, 0.3), alpha=(0.0, 0.0), d=(0.0, 0.0), offset=(0.0, 0.1),
                  lower=(-3.0, -3.0), upper=(3.0, 3.0))
    q = np.array([0.4, -0.9])
    E = forward_kinematics(q, arm)
    np.testing.assert_allclose(E[:2, 3], [0.5 * np.cos(0.4) + 0.3 * np.cos(0.4 - 0.8),
                                          0.5 * np.sin(0.4) + 0.3 * np.sin(0.4 - 0.8)],
                               atol=1e-15)
    assert arm.dof == 2


def test_fk_rejects_bad_joint_vectors():
    with pytest.raises(ValueError, match=r'joint positions must have shape \(7,\)'):
        forward_kinematics(np.zeros(6))
    with pytest.raises(ValueError, match='joint positions contains NaN'):
        forward_kinematics([0.0, np.nan, 0, 0, 0, 0, 0])


def test_dh_table_validation():
    good = dict(a=(0.0, 0.1), alpha=(0.0, 0.0), d=(0.0, 0.0), offset=(0.0, 0.0),
                lower=(-1.0, -1.0), upper=(1.0, 1.0))
    DHTable(**good)
    with pytest.raises(ValueError, match='column d has 1 entries, expected 2'):
        DHTable(**dict(good, d=(0.0,)))
    with pytest.raises(ValueError, match='3 joint names for 2 joints'):
        DHTable(**dict(good, names=('a', 'b', 'c')))
    with pytest.raises(ValueError, match='NaN or Inf'):
        DHTable(**dict(good, a=(np.nan, 0.0)))
    with pytest.raises(ValueError, match='NaN or Inf'):
        DHTable(**good, base_height=np.inf)
    with pytest.raises(ValueError, match='lower joint limit above its upper'):
        DHTable(**dict(good, lower=(-1.0, 2.0)))
    assert WAM_DH.dof == 7 and len(WAM_DH.names) == 7


def test_within_limits():
    assert within_limits(WAM_READY)
    assert within_limits(WAM_DH.upper) and within_limits(WAM_DH.lower)
    q = np.array(WAM_READY)
    q[3] = 3.15                                        # J4 upper limit 3.1
    assert not within_limits(q)
    assert within_limits(q, margin=0.1)
    q[3] = -0.95                                       # J4 lower limit -0.9
    assert not within_limits(q)
