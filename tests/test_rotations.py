import numpy as np
import pytest
import torch

from ude_core.motion import rotations as rot

ORDERS = ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"]


def random_aa(n, seed=0):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * rng.uniform(0, np.pi - 1e-3, size=(n, 1))


def test_hand_worked_quarter_turns():
    rz = rot.axis_angle_to_matrix(np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(rz @ [1, 0, 0], [0, 1, 0], atol=1e-7)
    ry = rot.axis_angle_to_matrix(np.array([0.0, np.pi / 2, 0.0]))
    np.testing.assert_allclose(ry @ [0, 0, 1], [1, 0, 0], atol=1e-7)
    q = rot.axis_angle_to_quat(np.array([np.pi, 0.0, 0.0]))
    np.testing.assert_allclose(q, [0, 1, 0, 0], atol=1e-7)


@pytest.mark.parametrize("lib", ["numpy", "torch"])
def test_round_trips(lib):
    aa = random_aa(500)
    x = aa if lib == "numpy" else torch.tensor(aa)
    m = rot.axis_angle_to_matrix(x)
    for back in (rot.matrix_to_axis_angle(m), rot.quat_to_axis_angle(rot.matrix_to_quat(m)),
                 rot.sixd_to_axis_angle(rot.matrix_to_6d(m))):
        np.testing.assert_allclose(np.asarray(back), aa, atol=1e-6)
    mt = np.asarray(m)
    np.testing.assert_allclose(mt @ mt.transpose(0, 2, 1), np.broadcast_to(np.eye(3), mt.shape), atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(mt), 1.0, atol=1e-6)


def test_small_angles_stay_exact():
    aa = np.array([[1e-9, 0, 0], [0, 3e-6, 0], [0, 0, 0]])
    np.testing.assert_allclose(rot.matrix_to_axis_angle(rot.axis_angle_to_matrix(aa)), aa, atol=1e-12)


def test_torch_gradients_are_finite_at_zero():
    aa = torch.zeros(4, 3, requires_grad=True)
    rot.matrix_to_6d(rot.axis_angle_to_matrix(aa)).sum().backward()
    assert torch.isfinite(aa.grad).all()


def test_numpy_and_torch_agree():
    aa = random_aa(50, seed=3)
    np.testing.assert_allclose(rot.axis_angle_to_quat(aa), rot.axis_angle_to_quat(torch.tensor(aa)).numpy(), atol=1e-12)


def test_sixd_accepts_any_vector():
    m = rot.sixd_to_matrix(np.random.default_rng(1).normal(size=(100, 6)))
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-6)


def test_quat_mul_composes_like_matrices():
    a, b = random_aa(20, 1), random_aa(20, 2)
    qa, qb = rot.axis_angle_to_quat(a), rot.axis_angle_to_quat(b)
    np.testing.assert_allclose(rot.quat_to_matrix(rot.quat_mul(qa, qb)),
                               rot.axis_angle_to_matrix(a) @ rot.axis_angle_to_matrix(b), atol=1e-7)
    np.testing.assert_allclose(rot.quat_mul(qa, rot.quat_conj(qa)), np.tile([1, 0, 0, 0], (20, 1)), atol=1e-7)


def test_slerp_halfway_is_half_angle():
    a = rot.axis_angle_to_quat(np.zeros(3))
    b = rot.axis_angle_to_quat(np.array([0, 1.2, 0]))
    mid = rot.quat_slerp(a, b, 0.5)
    np.testing.assert_allclose(rot.quat_to_axis_angle(mid), [0, 0.6, 0], atol=1e-7)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_round_trip(order):
    ang = np.random.default_rng(5).uniform(-85, 85, size=(200, 3))
    back = rot.matrix_to_euler(rot.euler_to_matrix(ang, order), order)
    np.testing.assert_allclose(back, ang, atol=1e-4)


def test_euler_order_is_intrinsic_left_to_right():
    m = rot.euler_to_matrix(np.array([90.0, 90.0, 0.0]), "ZX" + "Y")
    rz = rot.axis_angle_to_matrix(np.array([0, 0, np.pi / 2]))
    rx = rot.axis_angle_to_matrix(np.array([np.pi / 2, 0, 0]))
    np.testing.assert_allclose(m, rz @ rx, atol=1e-7)
