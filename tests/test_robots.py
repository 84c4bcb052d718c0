"""Tests of ``robots``: forward kinematics, geometric Jacobians, second derivatives, input checks.

References used here, all independent of the fast kernel in ``robots/_fk.py``:

* a modified-DH model of the Panda written below from Franka's published parameters;
* pytorch-kinematics (``backend="pk"`` / ``robot.pk_chain``) for every robot;
* autograd and central finite differences;
* the URDF text itself (parsed with ``xml.etree``) for joint names and limits.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import torch

import robots
from torch_argmin import roll_pitch_yaw

F64 = torch.float64


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def random_q(robot, n: int, seed: int) -> torch.Tensor:
    """``n`` configurations drawn uniformly inside the robot's joint limits, ``(n, dof)``."""
    gen = torch.Generator().manual_seed(seed)
    u = torch.rand(n, robot.dof, generator=gen, dtype=F64)
    lo, hi = robot.lower.to(F64).cpu(), robot.upper.to(F64).cpu()
    return (lo + (hi - lo) * u).to(dtype=robot.dtype, device=robot.device)


def rowwise_jacobian(fn, q: torch.Tensor) -> torch.Tensor:
    """Autograd Jacobian of a row-wise map ``fn: (B, dof) -> (B, m)``, returned as ``(B, m, dof)``.

    Row b of ``fn(q)`` depends on ``q[b]`` only, so the gradient of the column sum of output k
    holds, in row b, the derivatives of output k of sample b.
    """
    q = q.detach().clone().requires_grad_(True)
    out = fn(q)
    cols = [torch.autograd.grad(out[:, k].sum(), q, retain_graph=True)[0]
            for k in range(out.shape[-1])]
    return torch.stack(cols, dim=1)


def rowwise_gradient(fn, q: torch.Tensor) -> torch.Tensor:
    """Autograd gradient ``(B, dof)`` of a row-wise scalar function ``fn: (B, dof) -> (B,)``."""
    q = q.detach().clone().requires_grad_(True)
    return torch.autograd.grad(fn(q).sum(), q)[0]


def rowwise_hessian(fn, q: torch.Tensor) -> torch.Tensor:
    """Autograd (double backward) Hessian ``(B, dof, dof)`` of a row-wise scalar function."""
    q = q.detach().clone().requires_grad_(True)
    (g,) = torch.autograd.grad(fn(q).sum(), q, create_graph=True)
    rows = [torch.autograd.grad(g[:, i].sum(), q, retain_graph=True)[0] for i in range(q.shape[-1])]
    return torch.stack(rows, dim=1)


def fd_hessian_of_gradient(fn, q: torch.Tensor, step: float = 1e-5) -> torch.Tensor:
    """Central differences of the autograd gradient, ``(B, dof, dof)``; row i = d grad / d q_i."""
    rows = []
    for i in range(q.shape[-1]):
        e = torch.zeros_like(q)
        e[:, i] = step
        rows.append((rowwise_gradient(fn, q + e) - rowwise_gradient(fn, q - e)) / (2.0 * step))
    return torch.stack(rows, dim=1)


def pose_scalar(position: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
    """A smooth-ish scalar of an end-effector pose, ``(..., 3), (..., 3, 3) -> (...)``.

    Mixes weighted position, a quadratic term, weighted rotation entries and roll/pitch/yaw
    (the latter are smooth in gradient even across atan2's branch cut, so the Hessian is defined).
    """
    dt, dev = position.dtype, position.device
    w = torch.tensor([0.7, -1.3, 2.1], dtype=dt, device=dev)
    c = torch.tensor([[0.3, -0.5, 0.2], [1.1, 0.4, -0.9], [-0.6, 0.8, 0.5]], dtype=dt, device=dev)
    rpy = roll_pitch_yaw(rotation)
    return (position @ w + 0.9 * (position * position).sum(-1) + (rotation * c).sum((-2, -1))
            + 0.5 * rpy[..., 0] - 0.8 * rpy[..., 1] + 0.3 * rpy[..., 2])


def max_rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a - b| / max |b| over the whole tensor."""
    return float((a - b).abs().max() / b.abs().max())


def skew_vector(w: torch.Tensor) -> torch.Tensor:
    """The vector of the skew-symmetric part of ``w (..., 3, 3)``."""
    return 0.5 * torch.stack((w[..., 2, 1] - w[..., 1, 2],
                              w[..., 0, 2] - w[..., 2, 0],
                              w[..., 1, 0] - w[..., 0, 1]), dim=-1)


# ----------------------------------------------------------------------------------------------
# 1. Panda FK against an independent modified-DH model
# ----------------------------------------------------------------------------------------------
# Franka Emika Panda, modified (Craig) DH parameters as published by Franka; joint i applies
# RotX(alpha_i) TransX(a_i) RotZ(q_i) TransZ(d_i), then the flange adds TransZ(0.107).
DH_A = [0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088]
DH_D = [0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0]
DH_ALPHA = [0.0, -math.pi / 2, math.pi / 2, math.pi / 2, -math.pi / 2, math.pi / 2, math.pi / 2]
DH_FLANGE_D = 0.107


def _rot_x(angle):
    t = np.zeros(np.shape(angle) + (4, 4))
    c, s = np.cos(angle), np.sin(angle)
    t[..., 0, 0] = 1.0
    t[..., 1, 1], t[..., 1, 2] = c, -s
    t[..., 2, 1], t[..., 2, 2] = s, c
    t[..., 3, 3] = 1.0
    return t


def _rot_z(angle):
    t = np.zeros(np.shape(angle) + (4, 4))
    c, s = np.cos(angle), np.sin(angle)
    t[..., 0, 0], t[..., 0, 1] = c, -s
    t[..., 1, 0], t[..., 1, 1] = s, c
    t[..., 2, 2] = 1.0
    t[..., 3, 3] = 1.0
    return t


def _trans(x=0.0, z=0.0):
    t = np.eye(4)
    t[0, 3], t[2, 3] = x, z
    return t


def panda_dh_fk(q: np.ndarray) -> np.ndarray:
    """Flange pose ``(N, 4, 4)`` of the Panda for ``q (N, 7)`` from the modified-DH table."""
    n = q.shape[0]
    t = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    for i in range(7):
        fixed = _rot_x(DH_ALPHA[i]) @ _trans(x=DH_A[i])
        t = t @ fixed @ _rot_z(q[:, i]) @ _trans(z=DH_D[i])
    return t @ _trans(z=DH_FLANGE_D)


def test_panda_fk_matches_modified_dh(panda):
    q = random_q(panda, 2000, seed=1)
    pose = panda.fk(q)
    ref = torch.from_numpy(panda_dh_fk(q.numpy()))
    pos_err = (pose.position - ref[:, :3, 3]).abs().max().item()
    rot_err = (pose.rotation - ref[:, :3, :3]).abs().max().item()
    assert pose.position.dtype == F64 and pose.rotation.dtype == F64
    assert pos_err < 1e-7, f"position error {pos_err:.3e} m"
    assert rot_err < 1e-9, f"rotation error {rot_err:.3e}"


def test_panda_fk_zero_configuration_known_flange(panda):
    # At q = 0 the DH table gives the flange at x = 0.088, z = 0.333 + 0.316 + 0.384 - 0.107,
    # pointing straight down (rotation diag(1, -1, -1)).
    pose = panda.fk(torch.zeros(7, dtype=F64))
    expected = torch.tensor([0.088, 0.0, 0.333 + 0.316 + 0.384 - 0.107], dtype=F64)
    torch.testing.assert_close(pose.position, expected, atol=1e-12, rtol=0)
    torch.testing.assert_close(pose.rotation, torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=F64)),
                               atol=1e-12, rtol=0)


def test_rotation_is_orthonormal_for_all_robots(all_robots):
    for name, robot in all_robots.items():
        rot = robot.fk(random_q(robot, 200, seed=2)).rotation
        eye = torch.eye(3, dtype=F64).expand_as(rot)
        torch.testing.assert_close(rot @ rot.transpose(-1, -2), eye, atol=1e-12, rtol=0, msg=name)
        torch.testing.assert_close(torch.linalg.det(rot), torch.ones(200, dtype=F64), atol=1e-12,
                                   rtol=0, msg=name)


# ----------------------------------------------------------------------------------------------
# 2. Second derivatives: autograd Hessian vs finite differences of the autograd gradient
# ----------------------------------------------------------------------------------------------
# pytorch-kinematics' default (analytical_grad=True) backward returns a first derivative that is
# not itself differentiated correctly, so Hessians through it lose the curvature. The fast
# kernel must give exact second derivatives; this test checks them against central differences.
def test_panda_hessian_matches_finite_differences(panda):
    q = random_q(panda, 4, seed=3)

    def f(qq):
        pose = panda.fk(qq)
        return pose_scalar(pose.position, pose.rotation)

    hess = rowwise_hessian(f, q)
    fd = fd_hessian_of_gradient(f, q)
    err = max_rel_err(hess, fd)
    assert err < 1e-6, f"relative Hessian error {err:.3e}"
    torch.testing.assert_close(hess, hess.transpose(-1, -2), atol=1e-10, rtol=0)
    # Curvature is really there (a dropped second derivative would give zeros here).
    assert hess.abs().max() > 1e-2


def test_panda_position_hessian_each_coordinate(panda):
    # Each position coordinate separately: d^2 p_k / dq^2, so no term can hide another.
    q = random_q(panda, 3, seed=4)
    for k in range(3):
        def f(qq, k=k):
            return panda.fk(qq).position[..., k]

        err = max_rel_err(rowwise_hessian(f, q), fd_hessian_of_gradient(f, q))
        assert err < 1e-6, f"coordinate {k}: relative Hessian error {err:.3e}"


def test_panda_roll_pitch_hessian(panda):
    q = random_q(panda, 3, seed=5)

    def f(qq):
        rpy = roll_pitch_yaw(panda.fk(qq).rotation)
        return 1.3 * rpy[..., 0] - 0.7 * rpy[..., 1]

    err = max_rel_err(rowwise_hessian(f, q), fd_hessian_of_gradient(f, q))
    assert err < 1e-6, f"relative Hessian error {err:.3e}"


# ----------------------------------------------------------------------------------------------
# 3. Fast kernel vs pytorch-kinematics for every robot
# ----------------------------------------------------------------------------------------------
# pytorch-kinematics parses URDF <origin> xyz/rpy as float32 before casting the chain to float64,
# so its frames carry float32 rounding of the offsets (~1e-8 relative). Measured maximum
# differences from the fast kernel (which reads the URDF in float64): position 2.4e-8 m for the
# Panda, up to 1.5e-7 m for the Kinova; rotation ~3e-16 for the Panda (its rpy are exact
# multiples of pi/2 that survive the cast), up to 3.4e-7 for the Kinova. Hence the looser
# tolerances for the other robots; they are still far below any modelling error.
def _tolerances(name: str) -> tuple[float, float]:
    """(position / linear-Jacobian tolerance, rotation / angular-Jacobian tolerance)."""
    return (1e-7, 1e-9) if name == "panda" else (5e-7, 1e-6)


@pytest.mark.parametrize("name", robots.available())
def test_fast_matches_pk_values(all_robots, name):
    robot = all_robots[name]
    pos_tol, rot_tol = _tolerances(name)
    q = random_q(robot, 300, seed=6)
    fast, ref = robot.fk(q), robot.fk(q, backend="pk")
    assert ref.position.shape == fast.position.shape == (300, 3)
    assert ref.rotation.shape == fast.rotation.shape == (300, 3, 3)
    pos_err = (fast.position - ref.position).abs().max().item()
    rot_err = (fast.rotation - ref.rotation).abs().max().item()
    assert pos_err < pos_tol, f"{name}: position difference {pos_err:.3e} m"
    assert rot_err < rot_tol, f"{name}: rotation difference {rot_err:.3e}"


@pytest.mark.parametrize("name", robots.available())
def test_fast_jacobian_matches_pk(all_robots, name):
    robot = all_robots[name]
    pos_tol, rot_tol = _tolerances(name)
    q = random_q(robot, 50, seed=7)
    jac = robot.jacobian(q)
    assert jac.shape == (50, 6, robot.dof)
    # Linear rows: autograd derivative of pytorch-kinematics' position.
    lin_ref = rowwise_jacobian(lambda qq: robot.fk(qq, backend="pk").position, q)
    lin_err = (jac[:, :3] - lin_ref).abs().max().item()
    assert lin_err < pos_tol, f"{name}: linear Jacobian difference {lin_err:.3e}"
    # Both rows of pytorch-kinematics' own geometric Jacobian (root frame).
    pk_jac = robot.pk_chain.jacobian(q)
    assert pk_jac.shape == (50, 6, robot.dof)
    ang_err = (jac[:, 3:] - pk_jac[:, 3:]).abs().max().item()
    assert ang_err < rot_tol, f"{name}: angular Jacobian difference {ang_err:.3e}"
    lin_err_pk = (jac[:, :3] - pk_jac[:, :3]).abs().max().item()
    assert lin_err_pk < pos_tol, f"{name}: linear Jacobian vs pk_chain.jacobian {lin_err_pk:.3e}"


@pytest.mark.parametrize("name", robots.available())
def test_fast_hessian_matches_pk(all_robots, name):
    robot = all_robots[name]
    q = random_q(robot, 3, seed=8)

    def f(backend):
        def scalar(qq):
            pose = robot.fk(qq, backend=backend)
            return pose_scalar(pose.position, pose.rotation)
        return scalar

    h_fast = rowwise_hessian(f("fast"), q)
    h_pk = rowwise_hessian(f("pk"), q)
    # Same float32-origin caveat as above, relative to the Hessian's scale.
    tol = 1e-6 if name == "panda" else 1e-5
    err = max_rel_err(h_fast, h_pk)
    assert err < tol, f"{name}: relative Hessian difference {err:.3e}"
    # And the fast Hessian of every robot against finite differences of its own gradient.
    err_fd = max_rel_err(h_fast, fd_hessian_of_gradient(f("fast"), q))
    assert err_fd < 1e-6, f"{name}: relative Hessian error vs finite differences {err_fd:.3e}"


# ----------------------------------------------------------------------------------------------
# 4. Geometric Jacobian vs derivatives of the fast FK
# ----------------------------------------------------------------------------------------------
def _check_jacobian_against_fk(robot, q, atol):
    jac = robot.jacobian(q)
    # Linear rows: d position / dq.
    lin = rowwise_jacobian(lambda qq: robot.fk(qq).position, q)
    torch.testing.assert_close(jac[:, :3], lin, atol=atol, rtol=0)
    # Angular rows: dR/dq_i R^T is skew-symmetric, and its vector is column i of the angular part.
    n = q.shape[0]
    d_rot = rowwise_jacobian(lambda qq: robot.fk(qq).rotation.reshape(-1, 9), q)
    d_rot = d_rot.reshape(n, 3, 3, robot.dof).permute(0, 3, 1, 2)  # (n, dof, 3, 3)
    rot = robot.fk(q).rotation
    w = d_rot @ rot.transpose(-1, -2)[:, None]
    torch.testing.assert_close(w, -w.transpose(-1, -2), atol=atol, rtol=0)
    omega = skew_vector(w).transpose(-1, -2)  # (n, 3, dof)
    torch.testing.assert_close(jac[:, 3:], omega, atol=atol, rtol=0)


def test_panda_jacobian_matches_fk_derivatives(panda):
    _check_jacobian_against_fk(panda, random_q(panda, 200, seed=9), atol=1e-12)


def test_panda_jacobian_matches_finite_differences(panda):
    # Independent of autograd: central differences of the FK position, and of the rotation
    # for the angular rows.
    q = random_q(panda, 50, seed=10)
    jac = panda.jacobian(q)
    h = 1e-6
    rot = panda.fk(q).rotation
    for i in range(7):
        e = torch.zeros_like(q)
        e[:, i] = h
        plus, minus = panda.fk(q + e), panda.fk(q - e)
        dp = (plus.position - minus.position) / (2 * h)
        torch.testing.assert_close(jac[:, :3, i], dp, atol=1e-8, rtol=0)
        omega = skew_vector((plus.rotation - minus.rotation) / (2 * h) @ rot.transpose(-1, -2))
        torch.testing.assert_close(jac[:, 3:, i], omega, atol=1e-8, rtol=0)


@pytest.mark.parametrize("name", [n for n in robots.available() if n != "panda"])
def test_other_jacobians_match_fk_derivatives(all_robots, name):
    robot = all_robots[name]
    _check_jacobian_against_fk(robot, random_q(robot, 50, seed=11), atol=1e-12)


def test_panda_jacobian_is_differentiable(panda):
    # The Jacobian itself is documented as differentiable: its derivative must match finite
    # differences of it.
    q = random_q(panda, 2, seed=12)

    def f(qq):
        jac = panda.jacobian(qq)
        return (jac * jac).sum((-2, -1))

    err = max_rel_err(rowwise_hessian(f, q), fd_hessian_of_gradient(f, q))
    assert err < 1e-6, f"relative error {err:.3e}"


# ----------------------------------------------------------------------------------------------
# 5. Shapes, dtypes, input validation, names and limits
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("lead", [(), (5,), (4, 5), (2, 1, 3)])
def test_leading_shapes(panda, lead):
    n = int(np.prod(lead)) if lead else 1
    flat = random_q(panda, n, seed=13)
    q = flat.reshape(*lead, 7)
    pose = panda.fk(q)
    jac = panda.jacobian(q)
    assert pose.position.shape == (*lead, 3)
    assert pose.rotation.shape == (*lead, 3, 3)
    assert jac.shape == (*lead, 6, 7)
    flat_pose = panda.fk(flat)
    torch.testing.assert_close(pose.position.reshape(n, 3), flat_pose.position, atol=0, rtol=0)
    torch.testing.assert_close(pose.rotation.reshape(n, 3, 3), flat_pose.rotation, atol=0, rtol=0)
    torch.testing.assert_close(jac.reshape(n, 6, 7), panda.jacobian(flat), atol=0, rtol=0)
    pk_pose = panda.fk(q, backend="pk")
    assert pk_pose.position.shape == (*lead, 3)
    assert pk_pose.rotation.shape == (*lead, 3, 3)


def test_single_configuration_matches_batch_row(panda):
    q = random_q(panda, 6, seed=14)
    batch = panda.fk(q)
    for b in range(6):
        single = panda.fk(q[b])
        torch.testing.assert_close(single.position, batch.position[b], atol=1e-15, rtol=0)
        torch.testing.assert_close(single.rotation, batch.rotation[b], atol=1e-15, rtol=0)


def test_float32(panda):
    p32 = panda.to(dtype=torch.float32)
    assert p32.dtype == torch.float32 and p32.lower.dtype == torch.float32
    assert p32.upper.dtype == torch.float32
    assert panda.dtype == F64 and panda.lower.dtype == F64  # .to returns a copy
    q = random_q(panda, 500, seed=15)
    pose32, pose64 = p32.fk(q.float()), panda.fk(q)
    assert pose32.position.dtype == torch.float32 and pose32.rotation.dtype == torch.float32
    torch.testing.assert_close(pose32.position.double(), pose64.position, atol=1e-5, rtol=0)
    torch.testing.assert_close(pose32.rotation.double(), pose64.rotation, atol=1e-5, rtol=0)
    jac32 = p32.jacobian(q.float())
    assert jac32.dtype == torch.float32
    torch.testing.assert_close(jac32.double(), panda.jacobian(q), atol=1e-5, rtol=0)
    torch.testing.assert_close(p32.lower.double(), panda.lower, atol=1e-6, rtol=0)
    # float32 through the pytorch-kinematics backend too.
    pk32 = p32.fk(q[:20].float(), backend="pk")
    torch.testing.assert_close(pk32.position.double(), pose64.position[:20], atol=1e-5, rtol=0)
    # and a float64 q into the float32 robot is refused
    with pytest.raises(ValueError, match=r"^q:"):
        p32.fk(q)


def test_load_with_float32_dtype():
    r = robots.load("panda", dtype=torch.float32)
    assert r.dtype == torch.float32 and r.lower.dtype == torch.float32
    pose = r.fk(torch.zeros(7))
    assert pose.position.dtype == torch.float32


def _bad_inputs():
    good = torch.zeros(7, dtype=F64)
    nan = good.clone()
    nan[3] = float("nan")
    inf = torch.zeros(2, 7, dtype=F64)
    inf[1, 0] = float("inf")
    ninf = good.clone()
    ninf[6] = -float("inf")
    return {
        "last dim 6": torch.zeros(6, dtype=F64),
        "last dim 8 batched": torch.zeros(5, 8, dtype=F64),
        "transposed": torch.zeros(7, 5, dtype=F64),
        "0-dim": torch.tensor(0.0, dtype=F64),
        "nan": nan,
        "inf": inf,
        "-inf": ninf,
        "float32": good.float(),
        "int64": torch.zeros(7, dtype=torch.int64),
        "meta device": torch.zeros(7, dtype=F64, device="meta"),
        "list": [0.0] * 7,
        "numpy": np.zeros(7),
        "None": None,
    }


@pytest.mark.parametrize("case", list(_bad_inputs()))
@pytest.mark.parametrize("method", ["fk", "fk_pk", "jacobian"])
def test_bad_q_raises_value_error(panda, case, method):
    q = _bad_inputs()[case]
    call = {"fk": panda.fk, "fk_pk": lambda x: panda.fk(x, backend="pk"),
            "jacobian": panda.jacobian}[method]
    with pytest.raises(ValueError, match=r"^q:"):
        call(q)


def test_unknown_backend(panda):
    with pytest.raises(ValueError, match="backend"):
        panda.fk(torch.zeros(7, dtype=F64), backend="numpy")


def test_unknown_robot_lists_valid_names():
    with pytest.raises(ValueError) as info:
        robots.load("pandaa")
    msg = str(info.value)
    assert "pandaa" in msg
    for name in robots.available():
        assert repr(name) in msg or name in msg


def test_unknown_ee_link_lists_valid_links():
    with pytest.raises(ValueError) as info:
        robots.load("panda", ee_link="panda_link9")
    msg = str(info.value)
    assert "panda_link9" in msg
    for link in ("panda_link0", "panda_link7", "panda_link8", "panda_hand"):
        assert link in msg


def test_bad_dtype_rejected(panda):
    with pytest.raises(ValueError, match="dtype"):
        robots.load("panda", dtype=torch.int32)
    with pytest.raises(ValueError, match="dtype"):
        panda.to(dtype=torch.int64)


def test_available():
    assert robots.available() == ["kinova", "panda", "ur10", "ur3", "ur5", "xarm7", "z1"]


def test_panda_names_and_defaults(panda):
    assert panda.dof == 7
    assert panda.joint_names == [f"panda_joint{i}" for i in range(1, 8)]
    assert not any("finger" in j for j in panda.joint_names)
    assert panda.ee_link == "panda_link8"
    assert panda.lower.shape == panda.upper.shape == (7,)
    assert bool((panda.lower < panda.upper).all())


def test_panda_joint4_limits(panda):
    i = panda.joint_names.index("panda_joint4")
    assert panda.lower[i].item() == -3.0718
    assert panda.upper[i].item() == -0.0698


def _urdf_limits(path):
    """{joint name: (type, lower, upper)} straight from the URDF text."""
    out = {}
    for joint in ET.parse(path).getroot().findall("joint"):  # not <transmission><joint>
        limit = joint.find("limit")
        lo = hi = None
        if limit is not None:
            lo = float(limit.get("lower")) if limit.get("lower") is not None else None
            hi = float(limit.get("upper")) if limit.get("upper") is not None else None
        out[joint.get("name")] = (joint.get("type"), lo, hi)
    return out


@pytest.mark.parametrize("name", robots.available())
def test_limits_equal_urdf(all_robots, name):
    robot = all_robots[name]
    table = _urdf_limits(robot.urdf_path)
    assert len(robot.joint_names) == robot.dof == robot.lower.shape[0]
    checked = 0
    for i, joint in enumerate(robot.joint_names):
        kind, lo, hi = table[joint]
        assert kind in ("revolute", "continuous", "prismatic")
        if kind == "revolute" and lo is not None and hi is not None and lo < hi:
            assert robot.lower[i].item() == lo, (joint, robot.lower[i].item(), lo)
            assert robot.upper[i].item() == hi, (joint, robot.upper[i].item(), hi)
            checked += 1
    assert checked > 0


def test_custom_ee_link(panda):
    # panda_link8 is panda_link7 translated 0.107 m along link7's z axis.
    link7 = robots.load("panda", ee_link="panda_link7")
    assert link7.ee_link == "panda_link7"
    assert link7.joint_names == panda.joint_names
    q = random_q(panda, 100, seed=16)
    p7, p8 = link7.fk(q), panda.fk(q)
    torch.testing.assert_close(p8.position, p7.position + 0.107 * p7.rotation[..., :, 2],
                               atol=1e-12, rtol=0)
    torch.testing.assert_close(p8.rotation, p7.rotation, atol=1e-12, rtol=0)
    # A link higher up has fewer joints.
    link4 = robots.load("panda", ee_link="panda_link4")
    assert link4.joint_names == [f"panda_joint{i}" for i in range(1, 5)]
    assert link4.dof == 4


def test_fk_output_does_not_depend_on_batch_companions(panda):
    # Rows are independent: evaluating a row alone or among others gives the same bits.
    q = random_q(panda, 10, seed=17)
    full = panda.jacobian(q)
    part = panda.jacobian(q[3:5])
    torch.testing.assert_close(full[3:5], part, atol=0, rtol=0)


def test_empty_batch_and_non_contiguous_input(panda):
    empty = torch.zeros(3, 0, 7, dtype=F64)
    assert panda.fk(empty).position.shape == (3, 0, 3)
    assert panda.fk(empty).rotation.shape == (3, 0, 3, 3)
    assert panda.jacobian(empty).shape == (3, 0, 6, 7)
    q = random_q(panda, 5, seed=18)
    strided = q.T.contiguous().T  # same values, column-major storage
    assert not strided.is_contiguous()
    torch.testing.assert_close(panda.fk(strided).position, panda.fk(q).position, atol=0, rtol=0)
    torch.testing.assert_close(panda.jacobian(strided), panda.jacobian(q), atol=0, rtol=0)
    expanded = q[:1].expand(4, 7)
    torch.testing.assert_close(panda.fk(expanded).position, panda.fk(q[:1]).position.expand(4, 3),
                               atol=0, rtol=0)


def _both_layouts(kin, q, frames):
    """The kernel's two layouts on the same ``q``: (4x4-product outputs, planar outputs), each
    followed by the rotation's last row in that layout."""
    from robots import _fk

    small = _fk.FastKinematics.forward.__get__(kin)
    saved = _fk.PLANAR_FROM, _fk.PLANAR_FRAMES_FROM, _fk.PLANAR_ROW_FROM
    try:
        _fk.PLANAR_FROM = _fk.PLANAR_FRAMES_FROM = _fk.PLANAR_ROW_FROM = 10 ** 12
        product = small(q, frames) + (kin.last_row(q),)
        _fk.PLANAR_FROM = _fk.PLANAR_FRAMES_FROM = _fk.PLANAR_ROW_FROM = 0
        planar = small(q, frames) + (kin.last_row(q),)
    finally:
        _fk.PLANAR_FROM, _fk.PLANAR_FRAMES_FROM, _fk.PLANAR_ROW_FROM = saved
    return product, planar


def _prismatic_chain():
    """A made-up 4-joint chain with a prismatic joint in the middle (the registry has none)."""
    from robots._chain import ChainJoint, SerialChainData

    rng = np.random.default_rng(5)
    joints = []
    for i, kind in enumerate(("revolute", "prismatic", "revolute", "revolute")):
        off = np.eye(4)
        a = rng.normal(size=3)
        c, s = math.cos(a[0]), math.sin(a[0])
        off[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])
        off[:3, 3] = rng.normal(size=3) * 0.2
        axis = rng.normal(size=3)
        joints.append(ChainJoint(f"j{i}", kind, off, axis / np.linalg.norm(axis), -1.0, 1.0))
    tail = np.eye(4)
    tail[:3, 3] = (0.0, 0.0, 0.1)
    return SerialChainData("base", "tool", tuple(joints), tail)


@pytest.mark.parametrize("name", robots.available() + ["prismatic"])
@pytest.mark.parametrize("frames", [False, True])
def test_planar_layout_equals_product_layout(all_robots, name, frames):
    # Large batches take the planar layout: the same pose, frames and derivatives to rounding.
    from robots._fk import FastKinematics

    kin = FastKinematics(_prismatic_chain()) if name == "prismatic" else all_robots[name]._fast
    q = torch.rand(500, kin.dof, dtype=F64, generator=torch.Generator().manual_seed(3)) * 4 - 2
    q.requires_grad_(True)
    product, planar = _both_layouts(kin, q, frames)
    assert len(product) == len(planar) == (5 if frames else 3)
    torch.testing.assert_close(product[-1], product[1][:, 2], atol=1e-15, rtol=0)
    for a, b in zip(product, planar):
        assert a.shape == b.shape
        torch.testing.assert_close(b, a, atol=1e-14, rtol=0)
    w = [torch.randn(a.shape, dtype=F64, generator=torch.Generator().manual_seed(4)) for a in product]
    g_product = torch.autograd.grad(sum((a * wi).sum() for a, wi in zip(product, w)), q)[0]
    g_planar = torch.autograd.grad(sum((b * wi).sum() for b, wi in zip(planar, w)), q)[0]
    torch.testing.assert_close(g_planar, g_product, atol=1e-12, rtol=0)


def test_fast_matches_pk_values_large_batch(panda):
    # 2000 configurations run the planar layout; pytorch-kinematics is the reference.
    q = random_q(panda, 2000, seed=8)
    fast, ref = panda.fk(q), panda.fk(q, backend="pk")
    assert (fast.position - ref.position).abs().max().item() < 1e-7
    assert (fast.rotation - ref.rotation).abs().max().item() < 1e-9
    torch.testing.assert_close(panda.jacobian(q)[:7], panda.jacobian(q[:7]), atol=1e-14, rtol=0)


def _expansion(kin, q):
    from robots import _fk
    from robots import PoseExpansion

    pos, rot, dpos, axes = _fk.position_first_order(kin, q)
    return PoseExpansion(kin, q.shape[:-1], pos, rot, dpos, axes)


@pytest.mark.parametrize("name", robots.available() + ["prismatic"])
def test_pose_expansion_matches_autograd(all_robots, name):
    # The analytic first and contracted second derivatives of the end-link pose (the closed-form
    # Hessians rest on them) against autograd through the forward kinematics, for every arm and
    # a chain with a prismatic joint; the last-row shortcut equals the general contraction.
    from robots._fk import FastKinematics

    kin = FastKinematics(_prismatic_chain()) if name == "prismatic" else all_robots[name]._fast
    g = torch.Generator().manual_seed(11)
    q = torch.rand(6, kin.dof, dtype=F64, generator=g) * 3 - 1.5
    exp = _expansion(kin, q)
    w_pos = torch.randn(6, 3, dtype=F64, generator=g)
    w_rot = torch.randn(6, 3, 3, dtype=F64, generator=g)
    w_row = torch.zeros_like(w_rot)
    w_row[:, 2] = w_rot[:, 2]

    def pose(qi):
        pos, rot = kin.forward(qi[None])
        return pos[0], rot[0]

    for i in range(q.shape[0]):
        jp, jr = torch.autograd.functional.jacobian(pose, q[i])
        torch.testing.assert_close(exp.dposition[i], jp, atol=1e-12, rtol=0)
        torch.testing.assert_close(exp.drotation[i], jr, atol=1e-12, rtol=0)
        torch.testing.assert_close(exp.dlast_row[i], jr[2], atol=1e-12, rtol=0)
        for w in (w_rot, w_row):
            phi = lambda qi: (pose(qi)[0] * w_pos[i]).sum() + (pose(qi)[1] * w[i]).sum()
            want = torch.autograd.functional.hessian(phi, q[i])
            torch.testing.assert_close(exp.contract(w_pos, w)[i], want, atol=1e-11, rtol=0)
    torch.testing.assert_close(exp.contract(w_pos, weight_last_row=w_rot[:, 2]), exp.contract(w_pos, w_row),
                               atol=1e-13, rtol=0)
    with pytest.raises(ValueError, match="one of weight_rotation and weight_last_row"):
        exp.contract(w_pos)
    with pytest.raises(ValueError, match="one of weight_rotation and weight_last_row"):
        exp.contract(w_pos, w_rot, weight_last_row=w_rot[:, 2])


@pytest.mark.parametrize("name", ["panda", "prismatic"])
def test_planar_layout_in_slices_equals_whole(all_robots, name, monkeypatch):
    # Large batches run the planar layout in slices (cache-sized): the same outputs and gradients.
    from robots import _fk
    from robots._fk import FastKinematics

    kin = FastKinematics(_prismatic_chain()) if name == "prismatic" else all_robots[name]._fast
    q = (torch.rand(1000, kin.dof, dtype=F64, generator=torch.Generator().manual_seed(9)) * 4 - 2).requires_grad_(True)
    whole = kin.forward(q, frames=True) + (kin.last_row(q), kin.forward(q)[1])
    monkeypatch.setattr(_fk, "PLANAR_SLICE", 300)  # 4 slices, the last one short
    sliced = kin.forward(q, frames=True) + (kin.last_row(q), kin.forward(q)[1])
    for a, b in zip(whole, sliced):
        torch.testing.assert_close(b, a, atol=1e-15, rtol=0)
    g_whole = torch.autograd.grad(sum(a.sum() for a in whole), q)[0]
    g_sliced = torch.autograd.grad(sum(b.sum() for b in sliced), q)[0]
    torch.testing.assert_close(g_sliced, g_whole, atol=1e-13, rtol=0)


# -- the chain cache ------------------------------------------------------------------------------

def _same_chain(a, b):
    """Two robots with the same chain, bit for bit: joints, limits, kinematics."""
    assert a.joint_names == b.joint_names and a.ee_link == b.ee_link
    assert torch.equal(a.lower, b.lower) and torch.equal(a.upper, b.upper)
    q = torch.rand(5, a.dof, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    pa, pb = a.fk(q), b.fk(q)
    assert torch.equal(pa.position, pb.position) and torch.equal(pa.rotation, pb.rotation)


def test_a_loaded_chain_is_cached_exactly_and_read_without_the_parser(tmp_path, monkeypatch):
    from robots import _chain

    monkeypatch.setenv(_chain.CACHE_ENV, str(tmp_path))
    first = robots.load("panda")
    files = list((tmp_path / "chains").glob("*.json"))
    assert len(files) == 1

    def no_parser(path):
        raise AssertionError("the URDF was parsed although the chain is cached")

    monkeypatch.setattr(_chain, "load_urdf", no_parser)
    second = robots.load("panda")
    _same_chain(first, second)
    # another end link is another entry (and a link that does not exist is still refused by name)
    monkeypatch.undo()
    monkeypatch.setenv(_chain.CACHE_ENV, str(tmp_path))
    robots.load("panda", ee_link="panda_link7")
    assert len(list((tmp_path / "chains").glob("*.json"))) == 2
    with pytest.raises(ValueError, match="ee_link: expected a link of the URDF"):
        robots.load("panda", ee_link="nope")


def test_a_damaged_or_unwritable_cache_is_skipped(tmp_path, monkeypatch):
    from robots import _chain

    monkeypatch.setenv(_chain.CACHE_ENV, str(tmp_path))
    ref = robots.load("panda")
    (file,) = (tmp_path / "chains").glob("*.json")
    file.write_text('{"joints": [')  # a killed writer cannot leave this (os.replace), a disk error can
    _same_chain(robots.load("panda"), ref)
    assert file.read_text().startswith('{"root_link"')  # rewritten whole
    blocker = tmp_path / "file"
    blocker.write_text("")
    monkeypatch.setenv(_chain.CACHE_ENV, str(blocker))  # the cache folder cannot be made
    _same_chain(robots.load("panda"), ref)
