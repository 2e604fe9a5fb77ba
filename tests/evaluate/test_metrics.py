import numpy as np
import pytest

from clap.metrics import ade, constant_velocity, fde


def test_ade_and_fde_by_hand():
    gt = np.zeros((8, 3))
    pred = np.zeros((8, 3))
    pred[:, 0] = 3.0  # 3 m ahead everywhere
    pred[-1, 1] = 4.0  # last waypoint 3 m ahead, 4 m left: 5 m off
    pred[:, 2] = 1.0  # heading is ignored
    assert ade(pred, gt) == pytest.approx((7 * 3.0 + 5.0) / 8)
    assert fde(pred, gt) == pytest.approx(5.0)


def test_metrics_batch_and_check_shapes():
    pred = np.zeros((5, 8, 3))
    gt = np.ones((5, 8, 3))
    np.testing.assert_allclose(ade(pred, gt), np.full(5, np.sqrt(2)))
    with pytest.raises(ValueError, match="matching"):
        ade(np.zeros((8, 2)), np.zeros((8, 2)))
    with pytest.raises(ValueError, match="matching"):
        fde(np.zeros((4, 8, 3)), np.zeros((5, 8, 3)))


def test_constant_velocity_baseline():
    cv = constant_velocity(np.array([2.0, -4.0]))
    np.testing.assert_allclose(cv[0, :, 0], np.arange(1, 9))
    np.testing.assert_allclose(cv[1, :, 0], 2 * np.arange(1, 9))
    assert np.all(cv[..., 1:] == 0)
