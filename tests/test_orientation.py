"""Tests of ``torch_argmin.roll_pitch_yaw``.

Convention: R = Rz(yaw) Ry(pitch) Rx(roll), i.e. SciPy's intrinsic 'ZYX' sequence with angles
(yaw, pitch, roll); roll = atan2(R32, R33), pitch = -asin(R31), yaw = atan2(R21, R11).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from torch_argmin import roll_pitch_yaw

F64 = torch.float64


def rpy_matrix(roll, pitch, yaw):
    """Rz(yaw) Ry(pitch) Rx(roll) built from torch ops (differentiable in the angles)."""
    cr, sr = torch.cos(roll), torch.sin(roll)
    cp, sp = torch.cos(pitch), torch.sin(pitch)
    cy, sy = torch.cos(yaw), torch.sin(yaw)
    return torch.stack((
        torch.stack((cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr), dim=-1),
        torch.stack((sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr), dim=-1),
        torch.stack((-sp, cp * sr, cp * cr), dim=-1),
    ), dim=-2)


def test_matches_scipy_random_rotations():
    rot = Rotation.random(2000, random_state=0)
    mats = torch.from_numpy(rot.as_matrix())
    rpy = roll_pitch_yaw(mats)
    assert rpy.shape == (2000, 3) and rpy.dtype == F64
    yaw, pitch, roll = torch.from_numpy(rot.as_euler("ZYX")).unbind(-1)
    torch.testing.assert_close(rpy[:, 0], roll, atol=1e-10, rtol=0)
    torch.testing.assert_close(rpy[:, 1], pitch, atol=1e-10, rtol=0)
    torch.testing.assert_close(rpy[:, 2], yaw, atol=1e-10, rtol=0)


def test_round_trip_through_scipy():
    mats = Rotation.random(500, random_state=1).as_matrix()
    rpy = roll_pitch_yaw(torch.from_numpy(mats)).numpy()
    back = Rotation.from_euler("ZYX", rpy[:, ::-1]).as_matrix()
    np.testing.assert_allclose(back, mats, atol=1e-12, rtol=0)


def test_matches_definition_and_ranges():
    mats = torch.from_numpy(Rotation.random(1000, random_state=2).as_matrix())
    rpy = roll_pitch_yaw(mats)
    torch.testing.assert_close(rpy[:, 0], torch.atan2(mats[:, 2, 1], mats[:, 2, 2]), atol=1e-12, rtol=0)
    torch.testing.assert_close(rpy[:, 1], -torch.asin(mats[:, 2, 0]), atol=1e-10, rtol=0)
    torch.testing.assert_close(rpy[:, 2], torch.atan2(mats[:, 1, 0], mats[:, 0, 0]), atol=1e-12, rtol=0)
    assert bool((rpy[:, 1].abs() <= math.pi / 2).all())
    assert bool((rpy[:, [0, 2]].abs() <= math.pi).all())


def test_known_angles_recovered():
    roll = torch.tensor([0.3, -2.0, 3.0, 0.0], dtype=F64)
    pitch = torch.tensor([-0.4, 1.2, -1.5, 0.0], dtype=F64)
    yaw = torch.tensor([1.1, 0.2, -3.1, 0.0], dtype=F64)
    rpy = roll_pitch_yaw(rpy_matrix(roll, pitch, yaw))
    torch.testing.assert_close(rpy, torch.stack((roll, pitch, yaw), dim=-1), atol=1e-12, rtol=0)
    # and the individual elementary rotations
    a = torch.tensor(0.7, dtype=F64)
    z = torch.zeros((), dtype=F64)
    torch.testing.assert_close(roll_pitch_yaw(rpy_matrix(a, z, z)), torch.stack((a, z, z)))
    torch.testing.assert_close(roll_pitch_yaw(rpy_matrix(z, a, z)), torch.stack((z, a, z)))
    torch.testing.assert_close(roll_pitch_yaw(rpy_matrix(z, z, a)), torch.stack((z, z, a)))


@pytest.mark.parametrize("lead", [(), (4,), (2, 3), (2, 1, 5)])
def test_leading_shapes(lead):
    n = int(np.prod(lead)) if lead else 1
    mats = torch.from_numpy(Rotation.random(n, random_state=3).as_matrix())
    out = roll_pitch_yaw(mats.reshape(*lead, 3, 3))
    assert out.shape == (*lead, 3)
    torch.testing.assert_close(out.reshape(n, 3), roll_pitch_yaw(mats), atol=0, rtol=0)


def test_float32():
    mats = torch.from_numpy(Rotation.random(100, random_state=4).as_matrix())
    out32 = roll_pitch_yaw(mats.float())
    assert out32.dtype == torch.float32
    # Pitch through atan2 stays accurate in float32 (no asin blow-up near +-1).
    torch.testing.assert_close(out32.double(), roll_pitch_yaw(mats), atol=1e-5, rtol=0)


# Pitch within 1e-9 (and less) of +-pi/2, and exactly +-pi/2, for several roll/yaw values.
_NEAR = [1e-9, 1e-12, 1e-15, 0.0]


@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("delta", _NEAR)
def test_gradient_finite_near_gimbal_lock(sign, delta):
    roll = torch.tensor([0.0, 0.4, -2.5, 3.0], dtype=F64)
    yaw = torch.tensor([0.0, -1.0, 2.0, 0.7], dtype=F64)
    pitch = torch.full_like(roll, sign * (math.pi / 2 - delta))
    mats = rpy_matrix(roll, pitch, yaw).detach().requires_grad_(True)
    rpy = roll_pitch_yaw(mats)
    assert bool(torch.isfinite(rpy).all()), rpy
    torch.testing.assert_close(rpy[:, 1], pitch, atol=1e-7, rtol=0)
    for k in range(3):
        (g,) = torch.autograd.grad(rpy[:, k].sum(), mats, retain_graph=True)
        assert bool(torch.isfinite(g).all()), (k, g)
    # Also through the angle -> matrix map, as an optimiser would see it.
    angles = torch.stack((roll, pitch, yaw)).detach().requires_grad_(True)
    out = roll_pitch_yaw(rpy_matrix(*angles))
    (g,) = torch.autograd.grad((out * torch.tensor([0.3, -1.2, 0.8], dtype=F64)).sum(), angles)
    assert bool(torch.isfinite(g).all()), g


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_exact_singular_matrix(sign):
    # R31 = -+1 exactly, R32 = R33 = 0 exactly: pitch = +-pi/2, value and gradient finite.
    # Here R = [[0, ., .], [0, ., .], [-s, 0, 0]] for roll = yaw = 0 (column 1 = (0, 0, -s)).
    mats = torch.tensor([[0.0, 0.0, sign], [0.0, 1.0, 0.0], [-sign, 0.0, 0.0]], dtype=F64)
    mats = mats.requires_grad_(True)
    rpy = roll_pitch_yaw(mats)
    assert bool(torch.isfinite(rpy).all())
    assert rpy[1].item() == pytest.approx(sign * math.pi / 2, abs=1e-15)
    for k in range(3):
        (g,) = torch.autograd.grad(rpy[k], mats, retain_graph=True)
        assert bool(torch.isfinite(g).all()), (k, g)
    # second derivatives finite too (the solver differentiates through gradients)
    (g,) = torch.autograd.grad(rpy.sum(), mats, create_graph=True)
    (h,) = torch.autograd.grad(g.sum(), mats)
    assert bool(torch.isfinite(h).all())


def test_gradient_is_identity_through_angles_away_from_singularity():
    # roll_pitch_yaw inverts rpy_matrix, so d(rpy)/d(angles) = I; also close to (1e-4 from) the
    # singularity, where only the conditioning gets worse.
    for pitch0, tol in ((0.3, 1e-10), (math.pi / 2 - 1e-4, 1e-6), (-math.pi / 2 + 1e-4, 1e-6)):
        angles = torch.tensor([0.8, pitch0, -1.9], dtype=F64)
        jac = torch.autograd.functional.jacobian(lambda a: roll_pitch_yaw(rpy_matrix(*a)), angles)
        torch.testing.assert_close(jac, torch.eye(3, dtype=F64), atol=tol, rtol=0)


def test_gradcheck_away_from_singularity():
    mats = torch.from_numpy(Rotation.random(6, random_state=5).as_matrix())
    # keep clear of gimbal lock (|pitch| < 1.3) and of atan2's branch cut (|roll|, |yaw| < 3)
    rpy = roll_pitch_yaw(mats)
    keep = (rpy[:, 1].abs() < 1.3) & (rpy[:, 0].abs() < 3.0) & (rpy[:, 2].abs() < 3.0)
    mats = mats[keep]
    assert mats.shape[0] >= 3
    mats = mats.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(roll_pitch_yaw, (mats,), eps=1e-6, atol=1e-8, rtol=1e-6)
    assert torch.autograd.gradgradcheck(roll_pitch_yaw, (mats,), eps=1e-6, atol=1e-7, rtol=1e-5)


@pytest.mark.parametrize("bad", [
    torch.zeros(3, dtype=F64),
    torch.zeros(3, 4, dtype=F64),
    torch.zeros(4, 3, dtype=F64),
    torch.zeros(5, 2, 3, dtype=F64),
    torch.zeros(9, dtype=F64),
    torch.tensor(1.0, dtype=F64),
])
def test_wrong_shape_raises(bad):
    with pytest.raises(ValueError, match="rotation"):
        roll_pitch_yaw(bad)


def test_non_tensor_raises():
    with pytest.raises(ValueError, match="rotation"):
        roll_pitch_yaw(np.eye(3))


@pytest.mark.parametrize("delta", [1e-6, 1e-9, 1e-12, 1e-15])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_reconstruction_near_gimbal_lock(sign, delta):
    # Close to (but not at) gimbal lock the angles still describe the same rotation.
    roll = torch.tensor([0.4, -2.5, 3.0], dtype=F64)
    yaw = torch.tensor([-1.0, 2.0, 0.7], dtype=F64)
    pitch = torch.full_like(roll, sign * (math.pi / 2 - delta))
    mats = rpy_matrix(roll, pitch, yaw)
    back = rpy_matrix(*roll_pitch_yaw(mats).unbind(-1))
    torch.testing.assert_close(back, mats, atol=1e-9, rtol=0)


def test_reconstruction_at_float64_half_pi():
    roll = torch.tensor([0.4, -2.5], dtype=F64)
    yaw = torch.tensor([-1.0, 2.0], dtype=F64)
    pitch = torch.full_like(roll, math.pi / 2)  # cos(pitch) = 6.1e-17, not 0
    mats = rpy_matrix(roll, pitch, yaw)
    rpy = roll_pitch_yaw(mats)
    # the definition's formulas
    torch.testing.assert_close(rpy[:, 0], torch.atan2(mats[:, 2, 1], mats[:, 2, 2]), atol=1e-9, rtol=0)
    torch.testing.assert_close(rpy[:, 2], torch.atan2(mats[:, 1, 0], mats[:, 0, 0]), atol=1e-9, rtol=0)
    torch.testing.assert_close(rpy_matrix(*rpy.unbind(-1)), mats, atol=1e-9, rtol=0)
