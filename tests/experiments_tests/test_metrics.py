"""Tests of ``experiments.metrics`` on hand-made trajectories whose answers are worked out here:
the smoothness gap (first differences), the orientation gap, the residual of each benchmark
(ours and the authors' definitions), ``compare`` and its residual ratio, and the thresholds of
``within``.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torch_argmin as ta
from experiments import metrics, registry

from ._reproduction import T_SMALL

F64 = torch.float64
# A Panda configuration whose roll/pitch are far from the +-pi wrap of roll (checked below).
Q_CALM = (0.3, -0.2, 0.1, -1.8, 1.5, 1.2, -0.4)


def _problem(benchmark, robot, xi):
    """The benchmark's problem for trajectories like ``xi (N, T, d)`` (its context plays no part
    in the metrics: zeros)."""
    ctx = {"q_start": torch.zeros(1, robot.dof, dtype=F64), "x_goal": torch.zeros(1, 3, dtype=F64),
           "x_start": torch.zeros(1, 3, dtype=F64)}
    return registry.context_problem(benchmark, robot, xi.shape[1], "urdf", ctx)


def _ramp(q0, v, T):
    """``q_t = q0 + t v``, t = 0 .. T-1: first differences all equal to ``v``. ``(T, d)``."""
    t = torch.arange(T, dtype=F64)[:, None]
    return torch.as_tensor(q0, dtype=F64)[None] + t * torch.as_tensor(v, dtype=F64)[None]


def test_smoothness_gap_of_constant_velocity_ramps():
    T = 5  # four first differences per joint
    q0 = torch.tensor(Q_CALM, dtype=F64)
    va = [0.3, 0.4, 0.0, 0.0, 0.0, 0.0, 0.0]      # |va| = 0.5
    vr = [0.0, 0.0, 0.12, 0.0, 0.0, 0.05, 0.0]    # |vr| = 0.13
    vc = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]      # at rest
    xi_a = torch.stack([_ramp(q0, va, T), _ramp(q0, vc, T), _ramp(q0, vr, T)])
    xi_r = torch.stack([_ramp(q0, vr, T), _ramp(q0, va, T), _ramp(q0 + 1.0, vr, T)])
    gap = metrics.smoothness_gap(xi_a, xi_r)
    # |D1 q|_2 over all (T-1) x d entries = sqrt(T - 1) |v| = 2 |v|
    expected = torch.tensor([2 * abs(0.5 - 0.13), 2 * 0.5, 0.0], dtype=F64)
    assert gap.shape == (3,)
    torch.testing.assert_close(gap, expected, rtol=0, atol=1e-14)
    # symmetric, and zero against itself
    torch.testing.assert_close(metrics.smoothness_gap(xi_r, xi_a), expected, rtol=0, atol=1e-14)
    assert torch.equal(metrics.smoothness_gap(xi_a, xi_a), torch.zeros(3, dtype=F64))


def test_smoothness_gap_uses_first_differences_not_values():
    """An offset changes nothing; a single jump of size h in one joint gives |D1| = h."""
    T = 6
    base = torch.zeros(1, T, 7, dtype=F64)
    jump = base.clone()
    jump[0, 3:, 2] = 0.25  # one step of 0.25 between way-points 2 and 3
    gap = metrics.smoothness_gap(jump, base + 0.7)
    torch.testing.assert_close(gap, torch.tensor([0.25], dtype=F64), rtol=0, atol=1e-15)


def test_orientation_gap_against_itself_and_one_changed_way_point(panda):
    q = torch.tensor(Q_CALM, dtype=F64)
    rpy = ta.roll_pitch_yaw(panda.fk(q).rotation)
    assert abs(float(rpy[0])) < 2.5  # far from the roll wrap: differences are plain differences
    xi = torch.stack([_ramp(q, [0.01, -0.02, 0.0, 0.03, 0.0, -0.01, 0.02], T_SMALL)] * 2)
    assert torch.equal(metrics.orientation_gap(panda, xi, xi), torch.zeros(2, dtype=F64))

    changed = xi.clone()
    changed[0, 3, 1] += 0.2   # trajectory 0: joint 2 at way-point 3
    changed[1, 6, 5] += 0.15  # trajectory 1: joint 6 at way-point 6
    expected = []
    for n, (t, j) in enumerate(((3, 1), (6, 5))):
        a = ta.roll_pitch_yaw(panda.fk(changed[n, t]).rotation)
        r = ta.roll_pitch_yaw(panda.fk(xi[n, t]).rotation)
        expected.append(max(abs(float(a[0] - r[0])), abs(float(a[1] - r[1]))))
    assert min(expected) > 1e-3  # the changes are visible in roll or pitch
    gap = metrics.orientation_gap(panda, changed, xi)
    assert gap.shape == (2,)
    np.testing.assert_allclose(gap.numpy(), expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(metrics.orientation_gap(panda, xi, changed).numpy(), expected, rtol=0, atol=1e-12)


@pytest.fixture(scope="module")
def trajectories(panda):
    """Two trajectories ``(2, T, 7)`` and the end-effector positions of their way-points."""
    q = torch.tensor(Q_CALM, dtype=F64)
    xi = torch.stack([_ramp(q, [0.02, -0.01, 0.03, 0.02, -0.02, 0.01, 0.0], T_SMALL),
                      _ramp(q, [-0.03, 0.02, 0.0, 0.01, 0.02, -0.02, 0.05], T_SMALL)])
    with torch.no_grad():
        x = panda.fk(xi).position
    return xi, x


OFFSETS = torch.tensor([[0.03, 0.0, 0.04], [0.0, -0.06, 0.08]], dtype=F64)  # lengths 0.05 and 0.1


def test_residual_final_position(panda, trajectories):
    xi, x = trajectories
    res = metrics.residual(_problem("final-position", panda, xi), xi, x[:, -1] + OFFSETS)
    np.testing.assert_allclose(res.numpy(), [0.05, 0.1], rtol=0, atol=1e-13)
    # only q_T matters
    other = xi.clone()
    other[:, :-1] += 0.3
    np.testing.assert_allclose(metrics.residual(_problem("final-position", panda, other), other,
                                                x[:, -1] + OFFSETS).numpy(),
                               [0.05, 0.1], rtol=0, atol=1e-13)


@pytest.mark.parametrize("T", [T_SMALL, 7])
def test_residual_via_point_is_at_the_mid_way_point(panda, T):
    q = torch.tensor(Q_CALM, dtype=F64)
    xi = torch.stack([_ramp(q, [0.02, -0.01, 0.03, 0.02, -0.02, 0.01, 0.0], T),
                      _ramp(q, [-0.03, 0.02, 0.0, 0.01, 0.02, -0.02, 0.05], T)])
    mid = T // 2
    x_via = panda.fk(xi[:, mid]).position + OFFSETS
    res = metrics.residual(_problem("via-point", panda, xi), xi, x_via)
    np.testing.assert_allclose(res.numpy(), [0.05, 0.1], rtol=0, atol=1e-13)
    # moving every other way-point changes nothing
    other = xi.clone()
    keep = torch.arange(T) != mid
    other[:, keep] -= 0.2
    np.testing.assert_allclose(metrics.residual(_problem("via-point", panda, other), other, x_via).numpy(),
                               [0.05, 0.1], rtol=0, atol=1e-13)


def test_residual_final_configuration_compares_fk_of_q_T_and_q_m(panda, trajectories):
    xi, x = trajectories
    d = panda.dof
    q_0 = torch.zeros(2, d, dtype=F64)  # far from everything: it must be ignored
    # q_m = q_T: nothing left
    p_target = torch.cat((q_0, xi[:, -1]), 1)
    res = metrics.residual(_problem("final-configuration", panda, xi), xi, p_target)
    np.testing.assert_allclose(res.numpy(), [0.0, 0.0], rtol=0, atol=1e-14)
    # q_m elsewhere: the end-effector distance, computed directly
    q_m = xi[:, -1] + torch.tensor([0.1, -0.2, 0.0, 0.15, 0.0, 0.1, 0.4], dtype=F64)
    p_target = torch.cat((q_0, q_m), 1)
    expected = [float((panda.fk(xi[n, -1]).position - panda.fk(q_m[n]).position).norm()) for n in range(2)]
    assert min(expected) > 0.01
    res = metrics.residual(_problem("final-configuration", panda, xi), xi, p_target)
    np.testing.assert_allclose(res.numpy(), expected, rtol=0, atol=1e-13)
    # q_0 does not enter
    p_other = torch.cat((q_0 + 0.5, q_m), 1)
    np.testing.assert_allclose(metrics.residual(_problem("final-configuration", panda, xi), xi, p_other).numpy(),
                               expected, rtol=0, atol=1e-13)


def test_residual_authors_of_a_problem_of_no_benchmark(panda, trajectories):
    xi, x = trajectories

    class Elsewhere:  # a problem of no benchmark: the authors' residual is not defined for it
        robot = panda

    with pytest.raises(ValueError, match="benchmark"):
        metrics.residual_authors(Elsewhere(), xi, x[:, -1])


def test_compare_residual_ratio(panda, trajectories):
    """compare(): res_a, res_r and their ratio, with res_a = 0.05 and 0.1 placed by hand."""
    xi_r, x = trajectories
    p_target = x[:, -1] + OFFSETS
    xi_a = xi_r.clone()
    xi_a[:, :-1] += 0.01  # a different trajectory with the same q_T: same residual
    out = metrics.compare(_problem("final-position", panda, xi_r), xi_a, xi_r, p_target)
    assert set(out) == {"orientation_gap", "residual", "residual_ref", "residual_ratio", "smoothness_gap",
                        "residual_authors", "residual_ref_authors", "residual_ratio_authors",
                        "smoothness_gap_squared"}
    assert all(isinstance(v, np.ndarray) and v.dtype == np.float64 and v.shape == (2,) for v in out.values())
    np.testing.assert_allclose(out["residual"], [0.05, 0.1], rtol=0, atol=1e-13)
    np.testing.assert_allclose(out["residual_ref"], [0.05, 0.1], rtol=0, atol=1e-13)
    np.testing.assert_allclose(out["residual_ratio"], [1.0, 1.0], rtol=1e-11)
    # now a reference that ends elsewhere: res_r measured directly, ratio = res_a / res_r
    xi_r2 = xi_r.clone()
    xi_r2[:, -1] += torch.tensor([0.05, 0.05, 0.0, -0.05, 0.0, 0.0, 0.0], dtype=F64)
    res_r2 = (panda.fk(xi_r2[:, -1]).position - p_target).norm(dim=-1)
    out = metrics.compare(_problem("final-position", panda, xi_r2), xi_a, xi_r2, p_target)
    np.testing.assert_allclose(out["residual_ref"], res_r2.numpy(), rtol=0, atol=1e-13)
    np.testing.assert_allclose(out["residual_ratio"], np.array([0.05, 0.1]) / res_r2.numpy(), rtol=1e-12)
    np.testing.assert_allclose(out["smoothness_gap"], metrics.smoothness_gap(xi_a, xi_r2).numpy(), rtol=0,
                               atol=0)
    # an exact reference (res_r = 0) gives a huge ratio rather than inf or nan
    out = metrics.compare(_problem("final-position", panda, xi_r), xi_a, xi_r, x[:, -1])
    assert np.all(np.isfinite(out["residual_ratio"]))
    assert np.all(out["residual_ratio"] <= 1.0)  # 0 / clamp(0) = 0


def test_authors_residuals_and_squared_smoothness_gap(panda, trajectories):
    """The authors' definitions: (A) largest joint difference of q_T - q_m, (B) largest coordinate
    difference at the via way-point, (C) the end-effector distance; squared velocity norms."""
    xi, x = trajectories
    T = xi.shape[1]
    qm = xi[:, -1].clone()
    qm[:, 2] += torch.tensor([0.3, -0.1], dtype=F64)
    qm[:, 5] -= torch.tensor([0.1, 0.2], dtype=F64)
    p_a = torch.cat((xi[:, 0], qm), 1)
    torch.testing.assert_close(metrics.residual_authors(_problem("final-configuration", panda, xi), xi, p_a),
                               torch.tensor([0.3, 0.2], dtype=F64), rtol=0, atol=1e-14)
    via = panda.fk(xi[:, T // 2]).position + torch.tensor([[0.01, -0.04, 0.02], [0.0, 0.0, -0.07]], dtype=F64)
    torch.testing.assert_close(metrics.residual_authors(_problem("via-point", panda, xi), xi, via),
                               torch.tensor([0.04, 0.07], dtype=F64), rtol=0, atol=1e-14)
    goal = x[:, -1] + OFFSETS
    torch.testing.assert_close(metrics.residual_authors(_problem("final-position", panda, xi), xi, goal),
                               metrics.residual(_problem("final-position", panda, xi), xi, goal), rtol=0, atol=0)
    T5 = 5
    q0 = torch.tensor(Q_CALM, dtype=F64)
    a = torch.stack([_ramp(q0, [0.3, 0.4, 0, 0, 0, 0, 0], T5)])   # |D1| = 2 * 0.5 = 1.0
    r = torch.stack([_ramp(q0, [0.0, 0.0, 0.12, 0, 0, 0.05, 0], T5)])  # |D1| = 0.26
    torch.testing.assert_close(metrics.smoothness_gap(a, r, squared=True),
                               torch.tensor([1.0 - 0.26 ** 2], dtype=F64), rtol=0, atol=1e-14)


def test_within_thresholds():
    assert metrics.THRESHOLDS == {"orientation_gap": 0.1, "residual_ratio": 1.2, "smoothness_gap": 0.05,
                                  "residual_ratio_authors": 1.2, "smoothness_gap_squared": 0.05}
    m = {"orientation_gap": np.array([0.0, 0.0999, 0.1, 0.3]),
         "residual_ratio": np.array([1.1999, 1.2, 0.5, 1.21]),
         "smoothness_gap": np.array([0.05, 0.0499, 0.2, 0.0]),
         "residual_ratio_authors": np.array([1.1999, 1.2, 0.5, 1.21]),
         "smoothness_gap_squared": np.array([0.05, 0.0499, 0.2, 0.0]),
         "residual": np.array([9.0, 9.0, 9.0, 9.0])}  # no threshold: not reported
    w = metrics.within(m)
    assert set(w) == set(metrics.THRESHOLDS)
    assert w["orientation_gap"].tolist() == [True, True, False, False]
    assert w["residual_ratio"].tolist() == [True, False, True, False]
    assert w["smoothness_gap"].tolist() == [False, True, False, True]
