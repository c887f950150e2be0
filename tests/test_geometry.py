"""Geometry helpers against scipy and finite differences."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from lio.errors import LioError
from lio.geometry import (
    interpolate_rotations,
    normalize_quat_xyzw,
    quat_wxyz_to_xyzw,
    quat_xyzw_to_wxyz,
    remove_yaw,
    right_jacobian,
    rot_z,
    skew,
    so3_exp,
    so3_log,
    yaw_rad,
)

rng = np.random.default_rng(0)


def test_skew_is_cross_product():
    a, b = rng.normal(size=(2, 5, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", skew(a), b), np.cross(a, b))


def test_exp_log_round_trip_and_scipy():
    phi = rng.normal(size=(20, 3))
    np.testing.assert_allclose(so3_log(so3_exp(phi)), Rotation.from_rotvec(phi).as_rotvec(), atol=1e-12)
    np.testing.assert_allclose(so3_exp(phi), Rotation.from_rotvec(phi).as_matrix(), atol=1e-12)


@pytest.mark.parametrize("scale", [1e-8, 0.1, 1.0, 2.5])
def test_right_jacobian_by_finite_differences(scale):
    phi = rng.normal(size=3)
    phi *= scale / np.linalg.norm(phi)
    Jr = right_jacobian(phi)
    eps = 1e-6
    num = np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        num[:, k] = so3_log(so3_exp(phi).T @ so3_exp(phi + d)) / eps
    np.testing.assert_allclose(Jr, num, atol=1e-5)


def test_quaternion_orders():
    q_xyzw = Rotation.random(4, random_state=1).as_quat()
    q_wxyz = quat_xyzw_to_wxyz(q_xyzw)
    np.testing.assert_array_equal(q_wxyz[:, 0], q_xyzw[:, 3])
    np.testing.assert_array_equal(quat_wxyz_to_xyzw(q_wxyz), q_xyzw)


def test_normalize_makes_sign_continuous_and_rejects_garbage():
    q = Rotation.from_euler("z", np.linspace(0, 3, 10)[:, None]).as_quat()
    q[3::2] *= -1
    out = normalize_quat_xyzw(q * 1.01)
    assert np.all(np.sum(out[1:] * out[:-1], axis=1) > 0)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0)
    with pytest.raises(LioError, match="far from 1"):
        normalize_quat_xyzw(q * 3)


def test_yaw_and_remove_yaw():
    R = Rotation.from_euler("ZYX", [[0.7, 0.2, -0.3]]).as_matrix()
    np.testing.assert_allclose(yaw_rad(R), [0.7])
    np.testing.assert_allclose(rot_z(0.7) @ remove_yaw(R)[0], R[0], atol=1e-12)
    np.testing.assert_allclose(yaw_rad(remove_yaw(R)), [0.0], atol=1e-12)


def test_slerp_interpolation():
    t = np.array([0.0, 1.0])
    q = Rotation.from_euler("z", [[0.0], [1.0]]).as_quat()
    mid = interpolate_rotations(np.array([0.25, 2.0]), t, q)
    np.testing.assert_allclose(mid.as_euler("ZYX")[:, 0], [0.25, 1.0], atol=1e-12)


def test_yaw_gradients_match_central_differences():
    from lio.geometry import Rotation, so3_exp, yaw_gradient_body, yaw_gradient_world, yaw_rad

    rng = np.random.default_rng(5)
    Rs = Rotation.from_euler("zyx", rng.uniform([-3, -1.2, -3], [3, 1.2, 3], size=(20, 3))).as_matrix()
    h = 1e-6
    world = yaw_gradient_world(Rs)
    for R, g_world in zip(Rs, world, strict=True):
        fd_body = np.array([(yaw_rad(R @ so3_exp(h * e)) - yaw_rad(R @ so3_exp(-h * e))) / (2 * h) for e in np.eye(3)])
        fd_world = np.array([(yaw_rad(so3_exp(h * e) @ R) - yaw_rad(so3_exp(-h * e) @ R)) / (2 * h) for e in np.eye(3)])
        np.testing.assert_allclose(yaw_gradient_body(R), fd_body, atol=1e-6)
        np.testing.assert_allclose(g_world, fd_world, atol=1e-6)
    pitched = Rotation.from_euler("y", 90, degrees=True).as_matrix()  # body x vertical: yaw undefined
    assert yaw_gradient_body(pitched) is None
