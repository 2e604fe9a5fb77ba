"""Pose math against hand-computed values and the test vectors of the NAVSIM format notes."""

import math

import numpy as np
import pytest

from clap.navsim.poses import relative_se2, wrap_angle, yaw_from_quaternion
from clap.navsim.writer import quaternion_from_yaw


@pytest.mark.parametrize("yaw", [0.0, 0.3, -1.2, math.pi / 2, 3.0, -3.1])
def test_yaw_of_a_pure_z_rotation(yaw):
    assert yaw_from_quaternion(quaternion_from_yaw(yaw)) == pytest.approx(yaw, abs=1e-12)


def test_yaw_uses_the_given_formula_with_w_x_y_z_order():
    # q = (w, x, y, z) = (0.5, 0.5, 0.5, 0.5): 2(wz - xy) = 0, 1 - 2(y^2 + z^2) = 0 -> atan2(0, 0) = 0
    assert yaw_from_quaternion(np.array([0.5, 0.5, 0.5, 0.5])) == pytest.approx(0.0)
    # (w, x, y, z) = (0.8, 0.0, 0.0, 0.6): yaw = atan2(2*0.48, 1 - 0.72) = atan2(0.96, 0.28)
    assert yaw_from_quaternion(np.array([0.8, 0.0, 0.0, 0.6])) == pytest.approx(math.atan2(0.96, 0.28))
    # with x, y non-zero the minus sign of pyquaternion's formula matters:
    # (w, x, y, z) = (0.5, 0.5, -0.5, 0.5) -> atan2(2(0.25 + 0.25), 1 - 2(0.5)) = atan2(1, 0) = pi/2
    assert yaw_from_quaternion(np.array([0.5, 0.5, -0.5, 0.5])) == pytest.approx(math.pi / 2)


def test_yaw_normalises_the_quaternion():
    q = 3.7 * quaternion_from_yaw(0.9)
    assert yaw_from_quaternion(q) == pytest.approx(0.9)


def test_relative_se2_test_vectors():
    out = relative_se2(np.array([[10.0, 7.0, math.pi]]), np.array([10.0, 5.0, math.pi / 2]))
    np.testing.assert_allclose(out, [[2.0, 0.0, math.pi / 2]], atol=1e-12)
    out = relative_se2(np.array([[1.0, 0.0, -3.0]]), np.array([0.0, 0.0, 3.0]))
    np.testing.assert_allclose(out, [[-0.98999, -0.14112, 0.28319]], atol=1e-5)


def test_relative_se2_of_the_origin_is_zero_and_batches_broadcast():
    poses = np.array([[[5.0, -2.0, 1.0], [6.0, -2.0, 1.0]], [[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    origins = np.array([[5.0, -2.0, 1.0], [0.0, 0.0, 0.0]])
    out = relative_se2(poses, origins)
    np.testing.assert_allclose(out[0, 0], [0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(out[0, 1], [math.cos(1.0), -math.sin(1.0), 0.0], atol=1e-12)
    np.testing.assert_allclose(out[1, 1], [0.0, 1.0, 0.0], atol=1e-12)


@pytest.mark.parametrize(
    "angle, wrapped",
    [(0.0, 0.0), (math.pi + 0.1, -math.pi + 0.1), (-math.pi - 0.1, math.pi - 0.1), (6.0, 6.0 - 2 * math.pi),
     (-6.0, -6.0 + 2 * math.pi), (4 * math.pi + 0.5, 0.5)],
)
def test_wrap_angle(angle, wrapped):
    assert float(wrap_angle(angle)) == pytest.approx(wrapped, abs=1e-12)


def test_heading_difference_across_the_pi_seam_wraps():
    # origin heading 3.1, pose heading -3.1: the true turn is +0.0832, not -6.2
    out = relative_se2(np.array([[0.0, 0.0, -3.1]]), np.array([0.0, 0.0, 3.1]))
    assert out[0, 2] == pytest.approx(2 * math.pi - 6.2, abs=1e-12)
