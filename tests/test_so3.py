"""numpy SO(3) and SE(3) helpers against GTSAM's Rot3 and scipy's Rotation/Slerp."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from lbdu_gtsam import se3, so3
from lbdu_gtsam.errors import DataError


def _axes(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, 3))
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def _phis() -> np.ndarray:
    """Rotation vectors from 0 to just below pi, including the Taylor branches near 0."""
    rng = np.random.default_rng(0)
    angles = np.r_[0.0, 1e-12, 1e-9, 3e-8, 1e-6, 1e-4, 0.1, 1.0, 2.0, 3.0, np.pi - 1e-6,
                   np.pi - 1e-9]
    return _axes(rng, len(angles)) * angles[:, None]


@pytest.mark.parametrize("phi", list(_phis()), ids=lambda p: f"{np.linalg.norm(p):.3g}")
def test_exp_log_match_gtsam(phi: np.ndarray) -> None:
    R_gt = gtsam.Rot3.Expmap(phi).matrix()
    np.testing.assert_allclose(so3.exp(phi), R_gt, atol=1e-14)
    # log: GTSAM's Logmap, and the round trip recovers phi (angle below pi).
    np.testing.assert_allclose(so3.log(R_gt), gtsam.Rot3.Logmap(gtsam.Rot3(R_gt)), atol=1e-9)
    np.testing.assert_allclose(so3.log(so3.exp(phi)), phi, atol=1e-9)


def test_log_at_pi_is_a_valid_rotation_vector() -> None:
    for axis in np.eye(3):
        R = so3.exp(np.pi * axis)
        phi = so3.log(R)
        assert np.linalg.norm(phi) == pytest.approx(np.pi, abs=1e-9)
        np.testing.assert_allclose(so3.exp(phi), R, atol=1e-12)  # +pi or -pi axis: same R


@pytest.mark.parametrize("phi", list(_phis()[:-2]), ids=lambda p: f"{np.linalg.norm(p):.3g}")
def test_right_jacobian_matches_gtsam_and_its_definition(phi: np.ndarray) -> None:
    J = so3.right_jacobian(phi)
    np.testing.assert_allclose(J, gtsam.Rot3.ExpmapDerivative(phi), atol=1e-12)
    # Exp(phi + d) = Exp(phi) Exp(J_r d) + O(|d|^2), via GTSAM's maps.
    d = 1e-6 * np.array([0.3, -0.5, 0.8])
    lhs = gtsam.Rot3.Expmap(phi + d)
    rhs = gtsam.Rot3.Expmap(phi).compose(gtsam.Rot3.Expmap(J @ d))
    assert np.linalg.norm(gtsam.Rot3.Logmap(lhs.between(rhs))) < 1e-11


def test_hat_vee_and_batched_shapes() -> None:
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(2, 5, 3)), rng.normal(size=(2, 5, 3))
    W = so3.hat(a)
    assert W.shape == (2, 5, 3, 3)
    np.testing.assert_allclose(W @ b[..., None], np.cross(a, b)[..., None], atol=1e-14)
    np.testing.assert_array_equal(so3.vee(W), a)
    phi = 0.5 * a
    R = so3.exp(phi)
    assert R.shape == (2, 5, 3, 3) and so3.right_jacobian(phi).shape == (2, 5, 3, 3)
    np.testing.assert_allclose(R, Rotation.from_rotvec(phi.reshape(-1, 3)).as_matrix()
                               .reshape(2, 5, 3, 3), atol=1e-14)
    assert so3.log(R).shape == (2, 5, 3) and so3.quat_from_matrix(R).shape == (2, 5, 4)
    np.testing.assert_allclose(so3.log(R), phi, atol=1e-12)


def test_quaternions_match_scipy_near_zero_and_pi() -> None:
    rng = np.random.default_rng(2)
    angles = np.r_[0.0, 1e-9, 0.5, 2.0, np.pi - 1e-7, np.pi, rng.uniform(0, np.pi, 50)]
    rot = Rotation.from_rotvec(_axes(rng, len(angles)) * angles[:, None])
    q_xyzw = rot.as_quat()
    q_wxyz = np.c_[q_xyzw[:, 3], q_xyzw[:, :3]]
    np.testing.assert_allclose(so3.quat_to_matrix(q_wxyz), rot.as_matrix(), atol=1e-14)
    q = so3.quat_from_matrix(rot.as_matrix())
    assert np.all(q[:, 0] >= 0) and np.allclose(np.linalg.norm(q, axis=1), 1.0)
    # Same rotation up to the sign of q (q and -q); w >= 0 picks one.
    np.testing.assert_allclose(np.abs(np.sum(q * q_wxyz, axis=1)), 1.0, atol=1e-12)
    # Not normalized on input: quat_to_matrix normalizes.
    np.testing.assert_allclose(so3.quat_to_matrix(3.0 * q_wxyz), rot.as_matrix(), atol=1e-14)


def test_slerp_matches_scipy() -> None:
    rng = np.random.default_rng(3)
    for angle in (1e-9, 0.3, 2.5, np.pi - 1e-6):
        r0 = Rotation.from_rotvec(rng.normal(size=3))
        r1 = r0 * Rotation.from_rotvec(angle * _axes(rng, 1)[0])
        alpha = np.r_[0.0, 0.25, 0.5, 0.9, 1.0]
        want = Slerp([0.0, 1.0], Rotation.concatenate([r0, r1]))(alpha).as_matrix()

        def wxyz(r: Rotation) -> np.ndarray:
            x = r.as_quat()
            return np.r_[x[3], x[:3]]

        # Shortest path: the sign of either end does not matter.
        for q1 in (wxyz(r1), -wxyz(r1)):
            q = so3.slerp(np.tile(wxyz(r0), (5, 1)), np.tile(q1, (5, 1)), alpha)
            np.testing.assert_allclose(so3.quat_to_matrix(q), want, atol=1e-9)


def test_normalize_quat_rejects_zero_and_nan() -> None:
    q = np.array([[2.0, 0, 0, 0], [0, 0, 0, 0], [1.0, 1, 1, 1]])
    np.testing.assert_array_equal(so3.normalize_quat(q[[0, 2]], "f"), [[1, 0, 0, 0],
                                                                        [0.5, 0.5, 0.5, 0.5]])
    with pytest.raises(DataError, match=r"^f, line 12: zero quaternion"):
        so3.normalize_quat(q, "f", lines=np.array([11, 12, 13]))
    with pytest.raises(DataError, match=r"^b, field '/gt': message 1: zero quaternion or NaN"):
        so3.normalize_quat(np.array([[1.0, 0, 0, 0], [np.nan, 0, 0, 0]]), "b", field="/gt",
                           item="message")


def test_se3_make_and_inverse_match_gtsam() -> None:
    rng = np.random.default_rng(4)
    phi, t = rng.normal(size=(6, 3)), rng.normal(size=(6, 3))
    T = se3.make_T(so3.exp(phi), t)
    assert T.shape == (6, 4, 4)
    for k in range(6):
        pose = gtsam.Pose3(gtsam.Rot3.Expmap(phi[k]), t[k])
        np.testing.assert_allclose(T[k], pose.matrix(), atol=1e-14)
        np.testing.assert_allclose(se3.inverse(T[k]), pose.inverse().matrix(), atol=1e-14)
    np.testing.assert_allclose(se3.inverse(T) @ T, np.broadcast_to(np.eye(4), T.shape),
                               atol=1e-14)
