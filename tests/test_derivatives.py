"""Tests of ``torch_argmin.derivatives``: structured against dense derivatives and finite differences,
the block-sparse cross-Hessian, the block-banded and dense factorisations (free masks, damping),
and the active set / projected gradient of the box constraints.
"""
from __future__ import annotations

import math

import pytest
import torch

from torch_argmin import derivatives, roll_pitch_yaw
from torch_argmin.derivatives import BlockBanded, BlockSparseCross, DenseCross, DenseSymmetric
from torch_argmin.derivatives.structured import waypoint_blocks
from torch_argmin.trajectory import FinalConfiguration, FinalPosition, ViaPoint

F64 = torch.float64
F32 = torch.float32
T_SMALL = 6
B_SMALL = 3
BENCHMARKS = ("final-configuration", "via-point", "final-position")


def rel(got: torch.Tensor, want: torch.Tensor) -> float:
    """Max-norm relative error."""
    return float((got.double() - want.double()).abs().max() / want.double().abs().max().clamp_min(1e-300))


ROLL_D, PITCH_D = math.radians(-87.2), math.radians(-41.0)


def oriented_configurations(robot, n, seed, spread=0.5, pool=4000, window=0.6):
    """``n`` random configurations (middle of the joint range) whose end-effector roll and pitch
    are within ``window`` rad of the paper's targets, by rejection from a random pool (float64).
    Keeps the orientation term away from the roll wrap at +-pi, where it is discontinuous."""
    robot64 = robot.to(dtype=F64)
    g = torch.Generator().manual_seed(seed)
    lo, hi = robot64.lower, robot64.upper
    q = 0.5 * (lo + hi) + spread * (hi - lo) * (torch.rand(pool, robot.dof, generator=g, dtype=F64) - 0.5)
    rpy = roll_pitch_yaw(robot64.fk(q).rotation)
    keep = ((rpy[:, 0] - ROLL_D).abs() < window) & ((rpy[:, 1] - PITCH_D).abs() < window)
    assert int(keep.sum()) >= n, "not enough oriented configurations in the pool"
    return q[keep][:n]


def noisy_case(name, robot, batch, T, seed=0, noise=0.05):
    """``(problem, p, xi)`` of benchmark ``name``: a trajectory along the line between two oriented
    random configurations, moved off it by Gaussian noise, and a parameter near what it achieves."""
    q = oriented_configurations(robot, 2 * batch, seed)
    q0, q1 = q[:batch], q[batch:]
    g = torch.Generator().manual_seed(100 + seed)
    s = torch.linspace(0, 1, T, dtype=F64)[None, :, None]
    xi = q0[:, None] + s * (q1 - q0)[:, None] + noise * torch.randn(batch, T, robot.dof, generator=g, dtype=F64)
    xi = torch.maximum(torch.minimum(xi, robot.upper.double()), robot.lower.double())
    offset = 0.05 * torch.randn(batch, 3, generator=g, dtype=F64)
    fk = robot.to(dtype=F64).fk
    if name == "final-configuration":
        prob, p = FinalConfiguration(robot, T=T), torch.cat((q0, q1), -1)
    elif name == "via-point":
        mid = T // 2
        prob = ViaPoint(robot, q_start=q0.to(robot.dtype), x_goal=fk(q1).position.to(robot.dtype), mid=mid, T=T)
        p = fk(xi[:, mid]).position + offset
    else:
        prob = FinalPosition(robot, x_start=fk(q0).position.to(robot.dtype), T=T)
        p = fk(q1).position + offset
    roll = roll_pitch_yaw(fk(xi).rotation)[..., 0]
    assert float(roll.abs().max()) < math.pi - 0.3, "trajectory too close to the roll wrap"
    return prob, p.to(robot.dtype), xi.to(robot.dtype)


@pytest.fixture(scope="module")
def panda32(panda):
    return panda.to(dtype=F32)


@pytest.fixture(scope="module")
def cases(panda):
    return {name: noisy_case(name, panda, B_SMALL, T_SMALL, seed=i) for i, name in enumerate(BENCHMARKS)}


def fd_hessian(prob, xi, p, h=1e-5):
    """Central differences of the gradient: ``(B, n, n)``."""
    b, T, d = xi.shape
    n = T * d
    cols = []
    for j in range(n):
        e = torch.zeros(n, dtype=xi.dtype)
        e[j] = h
        e = e.reshape(T, d)
        gp = derivatives.gradient(prob, xi + e, p).reshape(b, n)
        gm = derivatives.gradient(prob, xi - e, p).reshape(b, n)
        cols.append((gp - gm) / (2 * h))
    return torch.stack(cols, dim=-1)


def fd_cross(prob, xi, p, h=1e-5):
    """Central differences of the gradient in ``p``: ``(B, n, m)``."""
    b, m = p.shape
    cols = []
    for j in range(m):
        e = torch.zeros(m, dtype=p.dtype)
        e[j] = h
        gp = derivatives.gradient(prob, xi, p + e).reshape(b, -1)
        gm = derivatives.gradient(prob, xi, p - e).reshape(b, -1)
        cols.append((gp - gm) / (2 * h))
    return torch.stack(cols, dim=-1)


# -- gradient, Hessian, cross-Hessian of the three problems -------------------------------------

@pytest.mark.parametrize("W", [1, 2, 4])
def test_lapack_band_storage_of_the_free_restricted_matrix(W):
    """``lapack_band(free)[b, k, j] = A_F[j + k, j]`` (zero past the end), with ``A_F`` the dense
    matrix whose fixed rows and columns are replaced by the identity's: every mask, including the
    last variables fixed and a problem with nothing free."""
    B, T, d = 4, 6, 3
    band, q = random_band(T, W, seed=10 + W, psd=False)
    h = BlockBanded(band, spd_blocks(B, T, d, seed=3) - torch.eye(d, dtype=F64))
    n = T * d
    free = random_free(B, n, seed=W)
    free[1, -4:] = False  # the last variables fixed
    free[2] = False  # nothing free
    dense = h.to_dense()
    for mask in (None, free):
        ab = h.lapack_band(mask)
        assert ab.shape == (B, W * d, n) and ab.dtype == F64
        for b in range(B):
            f = torch.ones(n, dtype=torch.bool) if mask is None else mask[b]
            ff = (f[:, None] & f[None, :]).to(F64)
            want = dense[b] * ff + torch.diag((~f).to(F64))
            got = torch.zeros(W * d, n, dtype=F64)
            for k in range(W * d):
                got[k, :n - k] = torch.diagonal(want, -k)
            torch.testing.assert_close(ab[b], got, rtol=0, atol=0)


@pytest.mark.parametrize("name", BENCHMARKS)
def test_gradient_matches_finite_differences(cases, name):
    prob, p, xi = cases[name]
    g = derivatives.gradient(prob, xi, p)
    assert g.shape == xi.shape and g.dtype == F64
    h = 1e-6
    flat = xi.reshape(B_SMALL, -1)
    fd = torch.zeros_like(flat)
    for j in range(flat.shape[1]):
        e = torch.zeros_like(flat)
        e[:, j] = h
        fd[:, j] = (prob.cost((flat + e).reshape(xi.shape), p) - prob.cost((flat - e).reshape(xi.shape), p)) / (2 * h)
    assert rel(g.reshape(B_SMALL, -1), fd) < 1e-6


@pytest.mark.parametrize("name", BENCHMARKS)
def test_structured_hessian_matches_dense(cases, name):
    prob, p, xi = cases[name]
    n = T_SMALL * 7
    hs = derivatives.hessian(prob, xi, p)
    assert isinstance(hs, BlockBanded)
    assert isinstance(derivatives.hessian(prob, xi, p, method="structured"), BlockBanded)
    hd = derivatives.hessian(prob, xi, p, method="dense")
    assert isinstance(hd, DenseSymmetric)
    s, d = hs.to_dense(), hd.to_dense()
    assert s.shape == d.shape == (B_SMALL, n, n) and s.dtype == F64
    torch.testing.assert_close(s, s.transpose(1, 2), rtol=0, atol=0)
    err = rel(s, d)
    assert err < 1e-9, err
    # the band is the joint terms' Hessian, the blocks the way-point terms'
    assert hs.blocks.shape == (B_SMALL, T_SMALL, 7, 7)
    assert hs.band.shape == (T_SMALL, 4)


@pytest.mark.parametrize("name", BENCHMARKS)
def test_structured_hessian_matches_finite_differences(cases, name):
    prob, p, xi = cases[name]
    s = derivatives.hessian(prob, xi, p).to_dense()
    fd = fd_hessian(prob, xi, p)
    err = rel(s, fd)
    assert err < 1e-6, err


@pytest.mark.parametrize("name", BENCHMARKS)
def test_waypoint_blocks_autograd_equals_analytic(cases, name):
    prob, p, xi = cases[name]
    a = waypoint_blocks(prob, xi, p, kinematics="analytic")
    g = waypoint_blocks(prob, xi, p, kinematics="autograd")
    auto = waypoint_blocks(prob, xi, p)
    assert a.shape == g.shape == (B_SMALL, T_SMALL, 7, 7)
    assert rel(a, g) < 1e-10
    torch.testing.assert_close(auto, a, rtol=0, atol=0)
    torch.testing.assert_close(a, a.transpose(-1, -2), rtol=0, atol=0)
    with pytest.raises(ValueError, match="kinematics"):
        waypoint_blocks(prob, xi, p, kinematics="numeric")


def test_waypoint_blocks_joint_only_terms_zero(panda):
    """A problem whose way-point terms are all zero-weight gives zero blocks."""
    prob, p, xi = noisy_case("final-configuration", panda, 2, T_SMALL)
    prob0 = FinalConfiguration(panda, T=T_SMALL, rho_o=0.0)
    for kin in ("analytic", "autograd"):
        blocks = waypoint_blocks(prob0, xi, p, kinematics=kin)
        assert blocks.shape == (2, T_SMALL, 7, 7)
        assert float(blocks.abs().max()) == 0.0
    torch.testing.assert_close(derivatives.hessian(prob0, xi, p).to_dense(),
                               derivatives.hessian(prob0, xi, p, method="dense").to_dense(), rtol=1e-12, atol=1e-9)


EXPECTED_ROWS = {"final-configuration": [0, T_SMALL - 1], "via-point": [T_SMALL // 2], "final-position": [T_SMALL - 1]}
PARAM_DIMS = {"final-configuration": 14, "via-point": 3, "final-position": 3}


@pytest.mark.parametrize("name", BENCHMARKS)
def test_cross_hessian(cases, name):
    prob, p, xi = cases[name]
    n, m = T_SMALL * 7, PARAM_DIMS[name]
    cs = derivatives.cross_hessian(prob, xi, p)
    assert isinstance(cs, BlockSparseCross)
    assert cs.rows.tolist() == EXPECTED_ROWS[name]
    assert cs.blocks.shape == (B_SMALL, len(EXPECTED_ROWS[name]), 7, m)
    cd = derivatives.cross_hessian(prob, xi, p, method="dense")
    assert isinstance(cd, DenseCross)
    s, d = cs.to_dense(), cd.to_dense()
    assert s.shape == d.shape == (B_SMALL, n, m)
    assert rel(s, d) < 1e-9
    err = rel(s, fd_cross(prob, xi, p))
    assert err < 1e-6, err
    if name == "final-configuration":  # -2 rho_b at (q_1, q_0) and (q_T, q_m), exactly
        want = torch.zeros(n, m, dtype=F64)
        want[:7, :7] = -2000.0 * torch.eye(7, dtype=F64)
        want[n - 7:, 7:] = -2000.0 * torch.eye(7, dtype=F64)
        torch.testing.assert_close(s, want.expand(B_SMALL, n, m), rtol=1e-14, atol=1e-10)


@pytest.mark.parametrize("name", BENCHMARKS)
def test_cross_jvp_and_rmatmul(cases, name):
    prob, p, xi = cases[name]
    n, m = T_SMALL * 7, PARAM_DIMS[name]
    g = torch.Generator().manual_seed(3)
    dp = torch.randn(B_SMALL, m, generator=g, dtype=F64)
    u = torch.randn(B_SMALL, n, generator=g, dtype=F64)
    cs = derivatives.cross_hessian(prob, xi, p)
    cd = derivatives.cross_hessian(prob, xi, p, method="dense")
    c = cd.to_dense()
    want = (c @ dp[..., None])[..., 0]
    jvp = derivatives.cross_jvp(prob, xi, p, dp)  # closed form (the targets' tangents)
    assert jvp.shape == (B_SMALL, n)
    assert rel(jvp, want) < 1e-10
    assert rel(derivatives.cross_jvp(prob, xi, p, dp, method="dense"), want) < 1e-12  # autograd
    grad, hess, cdp = derivatives.linearisation(prob, xi, p, dp)
    torch.testing.assert_close(cdp, jvp, rtol=1e-13, atol=1e-12)
    torch.testing.assert_close(grad, derivatives.gradient(prob, xi, p), rtol=1e-10, atol=1e-8)
    torch.testing.assert_close(hess.to_dense(), derivatives.hessian(prob, xi, p).to_dense(), rtol=1e-10, atol=1e-8)
    assert rel(cs.matmul(dp), want) < 1e-10
    assert rel(cd.matmul(dp), want) < 1e-12
    want_t = (c.transpose(1, 2) @ u[..., None])[..., 0]
    r = cs.rmatmul(u)
    assert r.shape == (B_SMALL, m)
    assert rel(r, want_t) < 1e-10
    assert rel(cd.rmatmul(u), want_t) < 1e-12


def test_block_sparse_cross_by_hand():
    g = torch.Generator().manual_seed(4)
    T, d, m, b = 5, 2, 3, 2
    blocks = torch.randn(b, 2, d, m, generator=g, dtype=F64)
    c = BlockSparseCross(torch.tensor([1, 4]), blocks, T)
    dense = torch.zeros(b, T, d, m, dtype=F64)
    dense[:, 1], dense[:, 4] = blocks[:, 0], blocks[:, 1]
    dense = dense.reshape(b, T * d, m)
    torch.testing.assert_close(c.to_dense(), dense, rtol=0, atol=0)
    dp = torch.randn(b, m, generator=g, dtype=F64)
    u = torch.randn(b, T * d, generator=g, dtype=F64)
    torch.testing.assert_close(c.matmul(dp), (dense @ dp[..., None])[..., 0], rtol=1e-14, atol=1e-14)
    torch.testing.assert_close(c.rmatmul(u), (dense.transpose(1, 2) @ u[..., None])[..., 0], rtol=1e-14, atol=1e-14)


def test_method_argument(cases):
    prob, p, xi = cases["via-point"]
    with pytest.raises(ValueError, match="method"):
        derivatives.hessian(prob, xi, p, method="sparse")
    with pytest.raises(ValueError, match="method"):
        derivatives.cross_hessian(prob, xi, p, method="sparse")


class _Quartic:
    """A user problem with only ``cost``: ``sum x^4 + p . x`` (no trajectory structure)."""

    def cost(self, xi, p):
        flat = xi.reshape(xi.shape[0], -1)
        return flat.pow(4).sum(-1) + (flat[:, : p.shape[1]] * p).sum(-1)


def test_generic_problem_uses_dense():
    g = torch.Generator().manual_seed(5)
    xi = torch.randn(2, 3, 2, generator=g, dtype=F64)
    p = torch.randn(2, 2, generator=g, dtype=F64)
    prob = _Quartic()
    h = derivatives.hessian(prob, xi, p)
    assert isinstance(h, DenseSymmetric)
    flat = xi.reshape(2, -1)
    torch.testing.assert_close(h.to_dense(), torch.diag_embed(12 * flat ** 2), rtol=1e-14, atol=1e-14)
    c = derivatives.cross_hessian(prob, xi, p)
    assert isinstance(c, DenseCross)
    want = torch.zeros(2, 6, 2, dtype=F64)
    want[:, 0, 0] = want[:, 1, 1] = 1.0
    torch.testing.assert_close(c.to_dense(), want, rtol=0, atol=0)
    with pytest.raises(ValueError, match="hessian: .structured. needs a trajectory problem"):
        derivatives.hessian(prob, xi, p, method="structured")


def test_structured_hessian_T50(panda):
    """The paper's size (T = 50, n = 350), one problem per benchmark."""
    for i, name in enumerate(BENCHMARKS):
        prob, p, xi = noisy_case(name, panda, 1, 50, seed=7 + i)
        s = derivatives.hessian(prob, xi, p).to_dense()
        d = derivatives.hessian(prob, xi, p, method="dense").to_dense()
        assert s.shape == (1, 350, 350)
        err = rel(s, d)
        assert err < 1e-9, (name, err)
        cs = derivatives.cross_hessian(prob, xi, p).to_dense()
        cd = derivatives.cross_hessian(prob, xi, p, method="dense").to_dense()
        assert rel(cs, cd) < 1e-9, name


def test_structured_derivatives_broadcast_context(panda):
    """ViaPoint with q_start and x_goal of batch 1 used for B = 4."""
    B = 4
    prob, p, xi = noisy_case("via-point", panda, B, T_SMALL, seed=9)
    one = ViaPoint(panda, q_start=prob.context["q_start"][0], x_goal=prob.context["x_goal"][:1],
                   mid=prob.mid, T=T_SMALL)
    assert one.batch_size == 1
    s = derivatives.hessian(one, xi, p).to_dense()
    assert s.shape == (B, T_SMALL * 7, T_SMALL * 7)
    assert rel(s, derivatives.hessian(one, xi, p, method="dense").to_dense()) < 1e-9
    c = derivatives.cross_hessian(one, xi, p).to_dense()
    assert rel(c, derivatives.cross_hessian(one, xi, p, method="dense").to_dense()) < 1e-9
    # the same as the explicitly repeated context
    rep = ViaPoint(panda, q_start=prob.context["q_start"][:1].expand(B, -1).clone(),
                   x_goal=prob.context["x_goal"][:1].expand(B, -1).clone(), mid=prob.mid, T=T_SMALL)
    torch.testing.assert_close(s, derivatives.hessian(rep, xi, p).to_dense(), rtol=1e-14, atol=1e-9)


def _like32(prob, robot32):
    ctx = {k: v.to(F32) for k, v in prob.context.items()}
    if isinstance(prob, FinalConfiguration):
        return FinalConfiguration(robot32, T=prob.T)
    if isinstance(prob, ViaPoint):
        return ViaPoint(robot32, mid=prob.mid, T=prob.T, **ctx)
    return FinalPosition(robot32, T=prob.T, **ctx)


@pytest.mark.parametrize("name", BENCHMARKS)
def test_structured_hessian_float32(cases, panda32, name):
    prob, p, xi = cases[name]
    prob32 = _like32(prob, panda32)
    xi32, p32 = xi.to(F32), p.to(F32)
    h64 = derivatives.hessian(prob, xi, p)
    h32 = derivatives.hessian(prob32, xi32, p32)
    assert h32.blocks.dtype == F32 and h32.to_dense().dtype == F32
    assert rel(h32.to_dense(), h64.to_dense()) < 1e-3
    assert rel(h32.blocks, h64.blocks) < 1e-3  # the way-point part alone
    c32 = derivatives.cross_hessian(prob32, xi32, p32).to_dense()
    assert c32.dtype == F32
    assert rel(c32, derivatives.cross_hessian(prob, xi, p).to_dense()) < 1e-3


# -- BlockBanded and DenseSymmetric -----------------------------------------------------------

def random_band(T, W, seed, psd=True):
    """A lower band ``(T, W)``: the Gram matrix of random banded rows (PSD) or random values."""
    g = torch.Generator().manual_seed(seed)
    if psd:
        # Q = R^T R with R upper-banded with W-1 super-diagonals: Q has bandwidth W-1.
        r = torch.zeros(T, T, dtype=F64)
        for t in range(T):
            for k in range(W):
                if t + k < T:
                    r[t, t + k] = torch.randn((), generator=g, dtype=F64)
        q = r.T @ r
    else:
        q = torch.zeros(T, T, dtype=F64)
        for k in range(W):
            v = torch.randn(T - k, generator=g, dtype=F64)
            q = q + torch.diag(v, -k) + (torch.diag(v, k) if k else 0)
    band = torch.zeros(T, W, dtype=F64)
    for k in range(W):
        band[k:, k] = torch.diagonal(q, -k)
    return band, q


def spd_blocks(B, T, d, seed, shift=0.5):
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(B, T, d, d, generator=g, dtype=F64)
    return a @ a.transpose(-1, -2) + shift * torch.eye(d, dtype=F64)


def dense_reference(band_q, blocks):
    """``kron(Q, I) + blockdiag(blocks)`` written out."""
    B, T, d, _ = blocks.shape
    h = torch.zeros(B, T * d, T * d, dtype=F64)
    for s in range(T):
        for t in range(T):
            h[:, s * d:(s + 1) * d, t * d:(t + 1) * d] = band_q[s, t] * torch.eye(d, dtype=F64)
        h[:, s * d:(s + 1) * d, s * d:(s + 1) * d] += blocks[:, s]
    return h


def restricted_solve(h, rhs, free=None, damping=None):
    """Solve ``(H_FF + damping I) x_F = rhs_F``, ``x_A = 0`` one problem at a time."""
    B, n, _ = h.shape
    out = torch.zeros(B, n, dtype=F64)
    for b in range(B):
        f = torch.ones(n, dtype=torch.bool) if free is None else free[b]
        hff = h[b][f][:, f]
        if damping is not None:
            hff = hff + float(damping[b]) * torch.eye(int(f.sum()), dtype=F64)
        out[b, f] = torch.linalg.solve(hff, rhs[b, f])
    return out


def random_free(B, n, seed, frac=0.3):
    g = torch.Generator().manual_seed(seed)
    free = torch.rand(B, n, generator=g) > frac
    free[0] = True  # one problem with everything free
    return free


@pytest.mark.parametrize("W", [1, 2, 4])
def test_block_banded_dense_and_matvec(W):
    B, T, d = 3, 7, 3
    band, q = random_band(T, W, seed=W, psd=False)
    blocks = spd_blocks(B, T, d, seed=1)
    blocks = blocks - 2.0 * torch.eye(d, dtype=F64)  # any symmetric blocks
    h = BlockBanded(band, blocks)
    assert (h.B, h.T, h.d, h.W, h.n) == (B, T, d, W, T * d)
    dense = h.to_dense()
    torch.testing.assert_close(dense, dense_reference(q, blocks), rtol=0, atol=1e-14)
    x = torch.randn(B, T * d, generator=torch.Generator().manual_seed(2), dtype=F64)
    torch.testing.assert_close(h.matvec(x), (dense @ x[..., None])[..., 0], rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(DenseSymmetric(dense).matvec(x), (dense @ x[..., None])[..., 0], rtol=0, atol=0)


@pytest.mark.parametrize("name", BENCHMARKS)
def test_block_banded_matvec_problem_hessian(cases, name):
    prob, p, xi = cases[name]
    h = derivatives.hessian(prob, xi, p)
    v = torch.randn(B_SMALL, T_SMALL * 7, generator=torch.Generator().manual_seed(6), dtype=F64)
    torch.testing.assert_close(h.matvec(v), (h.to_dense() @ v[..., None])[..., 0], rtol=1e-12, atol=1e-8)


@pytest.mark.parametrize("W", [2, 4])
@pytest.mark.parametrize("masked", [False, True])
def test_factor_positive_definite(W, masked):
    B, T, d = 4, 8, 3
    n = T * d
    band, q = random_band(T, W, seed=10 + W)
    blocks = spd_blocks(B, T, d, seed=11)
    bb = BlockBanded(band, blocks)
    dense = bb.to_dense()
    free = random_free(B, n, seed=12) if masked else None
    rhs = torch.randn(B, n, generator=torch.Generator().manual_seed(13), dtype=F64)
    want = restricted_solve(dense, rhs, free)
    for mat in (bb, DenseSymmetric(dense)):
        f = mat.factor(free)
        assert f.damping.shape == (B,) and f.ok.shape == (B,) and f.damped.shape == (B,)
        assert bool(f.ok.all()) and not bool(f.damped.any())
        assert float(f.damping.abs().max()) == 0.0
        x = f.solve(rhs)
        assert x.shape == (B, n)
        assert rel(x, want) < 1e-10, type(mat).__name__
        if free is not None:
            assert float(x[~free].abs().max()) == 0.0
            # the free rows of H x match rhs (x_A = 0, so H_FF x_F = rhs_F)
            hx = (dense @ x[..., None])[..., 0]
            assert rel(hx[free], rhs[free]) < 1e-10
    # block-banded and dense agree
    torch.testing.assert_close(bb.factor(free).solve(rhs), DenseSymmetric(dense).factor(free).solve(rhs),
                               rtol=1e-10, atol=1e-12)


def test_factor_free_mask_ignores_fixed_rhs():
    B, T, d = 2, 6, 3
    band, _ = random_band(T, 4, seed=20)
    bb = BlockBanded(band, spd_blocks(B, T, d, seed=21))
    free = random_free(B, T * d, seed=22, frac=0.5)
    free[0, :5] = False
    rhs = torch.randn(B, T * d, generator=torch.Generator().manual_seed(23), dtype=F64)
    noisy = rhs + 100.0 * (~free).to(F64)
    for mat in (bb, DenseSymmetric(bb.to_dense())):
        f = mat.factor(free)
        torch.testing.assert_close(f.solve(noisy), f.solve(rhs), rtol=0, atol=1e-12)


def indefinite_case(B=3, T=7, d=3, seed=30, bad=((1, 2), (2, 5))):
    """Problem 0 positive definite; each (problem, way-point) of ``bad`` gets a block with an
    eigenvalue of about -1000."""
    band, _ = random_band(T, 4, seed=seed)
    blocks = spd_blocks(B, T, d, seed=seed + 1)
    g = torch.Generator().manual_seed(seed + 2)
    for b, t in bad:
        v = torch.randn(d, generator=g, dtype=F64)
        v = v / v.norm()
        blocks[b, t] = blocks[b, t] - 1000.0 * torch.outer(v, v)
    return BlockBanded(band, blocks)


@pytest.mark.parametrize("B, bad", [(5, ((3, 4),)), (4, ((1, 0), (2, 6), (3, 3)))])
def test_factor_indefinite_some_of_batch(B, bad):
    """Only some problems of the batch need damping; the others keep their plain factor."""
    bb = indefinite_case(B=B, seed=35, bad=bad)
    dense = bb.to_dense()
    n = dense.shape[-1]
    expect = torch.zeros(B, dtype=torch.bool)
    expect[[b for b, _ in bad]] = True
    rhs = torch.randn(B, n, generator=torch.Generator().manual_seed(36), dtype=F64)
    for free in (None, random_free(B, n, seed=37, frac=0.2)):
        least = least_eig_free(dense, free)
        assert (least < 0).tolist() == expect.tolist()
        for mat in (bb, DenseSymmetric(dense)):
            f = mat.factor(free)
            assert bool(f.ok.all()) and f.damped.tolist() == expect.tolist(), type(mat).__name__
            assert bool((least + f.damping > 0).all())
            assert rel(f.solve(rhs), restricted_solve(dense, rhs, free, f.damping)) < 1e-8, type(mat).__name__


@pytest.mark.parametrize("B, bad", [(5, ((3, 4),)), (4, ((1, 0), (2, 6), (3, 3)))])
def test_lapack_and_block_routes_pick_the_same_damping(B, bad):
    """LAPACK tries the damping ladder level by level (fewer factorisations), the batched block
    route all levels at once: both keep the least level that works, so the same damping, also
    from a starting damping and on the free variables only."""
    plain = indefinite_case(B=B, seed=39, bad=bad)
    # the same blocks on a band Q = 950 I: H needs ~50 of the blocks' bound ~1100, so a lower
    # level of the ladder (0.1 of it) is the one kept
    band = torch.zeros(plain.T, 4, dtype=F64)
    band[:, 0] = 950.0
    for bb in (plain, BlockBanded(band, plain.blocks)):
        n = bb.n
        rhs = torch.randn(B, n, generator=torch.Generator().manual_seed(40), dtype=F64)
        start = torch.full((B,), 1e-3, dtype=F64)
        levels = set()
        for free in (None, random_free(B, n, seed=41, frac=0.2)):
            for st in (None, start):
                fl = bb.factor(free, route="lapack", start=st)
                fb = bb.factor(free, route="blocks", start=st)
                assert bool(fl.ok.all()) and bool(fb.ok.all())
                torch.testing.assert_close(fl.damping, fb.damping, rtol=1e-12, atol=0)
                torch.testing.assert_close(fl.solve(rhs), fb.solve(rhs), rtol=1e-9, atol=1e-12)
                safe = bb.damping_guess(torch.arange(B))
                rows = [b for b, _ in bad if float(fl.damping[b]) > 10 * (0.0 if st is None else float(st[b]))]
                levels |= {round(float(x), 3) for x in (fl.damping / safe)[rows]}
        assert levels == ({1.0} if bb is plain else {0.1}), levels


@pytest.mark.parametrize("B, bad", [(5, ((3, 4),)), (3, ((1, 2), (2, 5)))])
def test_damping_is_not_excessive(B, bad):
    """The damping is within a factor 2 of what is needed: minus the least eigenvalue of the
    way-point blocks (block-banded: kron(Q, I) is PSD) or of H_FF itself (dense)."""
    bb = indefinite_case(B=B, seed=38, bad=bad)
    dense = bb.to_dense()
    need_blocks = (-torch.linalg.eigvalsh(bb.blocks).amin(dim=(1, 2))).clamp(min=0.0)
    need_dense = (-least_eig_free(dense, None)).clamp(min=0.0)
    fb = bb.factor()
    fd = DenseSymmetric(dense).factor()
    assert bool((fb.damping <= 2.0 * need_blocks).all()), (fb.damping, need_blocks)
    assert bool((fd.damping <= 2.0 * need_dense).all()), (fd.damping, need_dense)
    assert bool((fd.damping >= need_dense).all())


def least_eig_free(dense, free):
    out = []
    for b in range(dense.shape[0]):
        f = torch.ones(dense.shape[-1], dtype=torch.bool) if free is None else free[b]
        out.append(float(torch.linalg.eigvalsh(dense[b][f][:, f]).min()))
    return torch.tensor(out, dtype=F64)


@pytest.mark.parametrize("masked", [False, True])
def test_factor_indefinite_is_damped(masked):
    bb = indefinite_case()
    dense = bb.to_dense()
    B, n = dense.shape[0], dense.shape[-1]
    free = None
    if masked:
        free = torch.ones(B, n, dtype=torch.bool)
        free[:, 0:2] = False
        free[2, 5 * 3:6 * 3] = False  # fixes problem 2's negative block: positive definite again
    least = least_eig_free(dense, free)
    expect_damped = least < 0
    assert bool(expect_damped[1]) and not bool(expect_damped[0])
    assert bool(expect_damped[2]) == (not masked)
    rhs = torch.randn(B, n, generator=torch.Generator().manual_seed(31), dtype=F64)
    for mat in (bb, DenseSymmetric(dense)):
        f = mat.factor(free)
        name = type(mat).__name__
        assert bool(f.ok.all()), name
        assert f.damped.tolist() == expect_damped.tolist(), (name, f.damping)
        assert bool((f.damping[expect_damped] > 0).all())
        assert bool((f.damping[~expect_damped] == 0).all())
        # the damping makes H_FF + damping I positive definite
        assert bool((least + f.damping > 0).all()), (name, least, f.damping)
        x = f.solve(rhs)
        want = restricted_solve(dense, rhs, free, f.damping)
        assert rel(x, want) < 1e-8, name
        if free is not None:
            assert float(x[~free].abs().max()) == 0.0


@pytest.mark.parametrize("masked", [False, True])
def test_factor_given_damping(masked):
    bb = indefinite_case(seed=40)
    dense = bb.to_dense()
    B, n = dense.shape[0], dense.shape[-1]
    free = random_free(B, n, seed=41) if masked else None
    lam = torch.tensor([0.0, 1500.0, 2500.0], dtype=F64)  # large enough for the indefinite ones
    rhs = torch.randn(B, n, generator=torch.Generator().manual_seed(42), dtype=F64)
    want = restricted_solve(dense, rhs, free, lam)
    results = []
    for mat in (bb, DenseSymmetric(dense)):
        f = mat.factor(free, damping=lam)
        torch.testing.assert_close(f.damping, lam, rtol=0, atol=0)
        assert f.damped.tolist() == [False, True, True]
        assert bool(f.ok.all())
        x = f.solve(rhs)
        assert rel(x, want) < 1e-10, type(mat).__name__
        results.append(x)
    torch.testing.assert_close(results[0], results[1], rtol=1e-10, atol=1e-12)


def test_factor_given_damping_on_positive_definite():
    """A forced damping is used even where plain Cholesky would succeed."""
    B, T, d = 2, 6, 2
    band, _ = random_band(T, 4, seed=50)
    bb = BlockBanded(band, spd_blocks(B, T, d, seed=51))
    lam = torch.tensor([0.25, 7.0], dtype=F64)
    rhs = torch.randn(B, T * d, generator=torch.Generator().manual_seed(52), dtype=F64)
    want = restricted_solve(bb.to_dense(), rhs, None, lam)
    for mat in (bb, DenseSymmetric(bb.to_dense())):
        f = mat.factor(damping=lam)
        torch.testing.assert_close(f.damping, lam, rtol=0, atol=0)
        assert rel(f.solve(rhs), want) < 1e-11


def test_solve_lu_exact_on_indefinite_matrices():
    """``solve_lu`` (Algorithm 1's undamped solve): the exact solution of ``H_FF x_F = rhs_F``
    also where H is indefinite (banded LU there, banded Cholesky elsewhere, on the CPU; dense LU
    for a DenseSymmetric), fixed variables at zero, nothing reported singular."""
    B, bad = 4, ((1, 0), (2, 6), (3, 3))
    bb = indefinite_case(B=B, seed=41, bad=bad)
    dense = bb.to_dense()
    n = dense.shape[-1]
    rhs = torch.randn(B, n, generator=torch.Generator().manual_seed(42), dtype=F64)
    for free in (None, random_free(B, n, seed=43, frac=0.2)):
        least = least_eig_free(dense, free)
        assert bool((least[[b for b, _ in bad]] < 0).all())  # indefinite where expected
        ref = restricted_solve(dense, rhs, free)
        for mat in (bb, DenseSymmetric(dense)):
            x, singular = mat.solve_lu(rhs, free)
            assert not bool(singular.any()), type(mat).__name__
            assert rel(x, ref) < 1e-10, type(mat).__name__
            if free is not None:
                assert float(x[~free].abs().max()) == 0.0


def test_solve_lu_reports_singular_problems():
    """A problem whose (free-restricted) matrix is singular is reported, with a zero solution;
    the others of the batch are solved as usual."""
    B, T, d = 3, 6, 2
    band = torch.zeros(T, 4, dtype=F64)  # no coupling: block diagonal
    blocks = spd_blocks(B, T, d, seed=44)
    blocks[1, 2] = torch.tensor([[1.0, 0.0], [0.0, 0.0]], dtype=F64)  # a zero row and column
    bb = BlockBanded(band, blocks)
    dense = bb.to_dense()
    rhs = torch.randn(B, T * d, generator=torch.Generator().manual_seed(45), dtype=F64)
    for mat in (bb, DenseSymmetric(dense)):
        x, singular = mat.solve_lu(rhs)
        assert singular.tolist() == [False, True, False], type(mat).__name__
        assert float(x[1].abs().max()) == 0.0
        for b in (0, 2):
            torch.testing.assert_close(x[b], torch.linalg.solve(dense[b], rhs[b]), rtol=1e-12, atol=1e-12)
    # holding the offending variable fixed makes the rest regular
    free = torch.ones(B, T * d, dtype=torch.bool)
    free[1, 2 * d + 1] = False
    x, singular = bb.solve_lu(rhs, free)
    assert not bool(singular.any())
    assert rel(x, restricted_solve(dense, rhs, free)) < 1e-12


def test_dense_factor_failure_reports_not_ok():
    """A matrix no damping can fix (NaN): ok is False and that problem's solution is zero."""
    good = torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=F64)
    bad = torch.tensor([[1.0, float("nan")], [float("nan"), 1.0]], dtype=F64)
    f = DenseSymmetric(torch.stack((good, bad))).factor()
    assert f.ok.tolist() == [True, False]
    rhs = torch.tensor([[1.0, 2.0], [3.0, 4.0]], dtype=F64)
    x = f.solve(rhs)
    torch.testing.assert_close(x[0], torch.linalg.solve(good, rhs[0]), rtol=1e-14, atol=1e-14)
    assert float(x[1].abs().max()) == 0.0


@pytest.mark.parametrize("name", BENCHMARKS)
def test_factor_problem_hessian(cases, name):
    """Factor the problems' Hessians: the solve satisfies (H_FF + damping I) x_F = rhs_F."""
    prob, p, xi = cases[name]
    h = derivatives.hessian(prob, xi, p)
    dense = h.to_dense()
    n = dense.shape[-1]
    free = random_free(B_SMALL, n, seed=60)
    rhs = torch.randn(B_SMALL, n, generator=torch.Generator().manual_seed(61), dtype=F64)
    for fr in (None, free):
        f = h.factor(fr)
        assert bool(f.ok.all())
        least = least_eig_free(dense, fr)
        assert f.damped.tolist() == (least <= 0).tolist()
        want = restricted_solve(dense, rhs, fr, f.damping)
        assert rel(f.solve(rhs), want) < 1e-8


# -- active set and projected gradient -------------------------------------------------------

def test_active_set_by_hand():
    lower = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], dtype=F64)
    upper = torch.ones(8, dtype=F64)
    xi = torch.tensor([0.0, 0.0, 0.5, 1.0, 1.0, 1e-12, 1e-6, 0.0], dtype=F64)
    grad = torch.tensor([2.0, -2.0, 3.0, -1.0, 1.0, 1.0, 1.0, 0.0], dtype=F64)
    # at lower pushing out: active; at lower pulled in: free; interior: free; at upper pushing out:
    # active; at upper pulled in: free; within tol of lower: active; outside tol: free; zero grad: free
    want = [True, False, False, True, False, True, False, False]
    act = derivatives.active_set(xi, grad, lower, upper)
    assert act.dtype == torch.bool and act.tolist() == want
    assert derivatives.active_set(xi, grad, lower, upper, tol=1e-5).tolist() == \
        [True, False, False, True, False, True, True, False]
    # batched with (T, d) bounds broadcasting against (B, T, d)
    xi_b = torch.stack((xi, upper - xi)).reshape(2, 2, 4)
    grad_b = torch.stack((grad, -grad)).reshape(2, 2, 4)
    act_b = derivatives.active_set(xi_b, grad_b, lower.reshape(2, 4), upper.reshape(2, 4))
    assert act_b.shape == (2, 2, 4)
    assert act_b[0].flatten().tolist() == want and act_b[1].flatten().tolist() == want


def test_projected_gradient_by_hand():
    lower = torch.zeros(6, dtype=F64)
    upper = torch.ones(6, dtype=F64)
    xi = torch.tensor([0.0, 0.0, 0.5, 0.5, 1.0, 1.0], dtype=F64)
    grad = torch.tensor([2.0, -0.3, 0.1, 5.0, -4.0, 0.2], dtype=F64)
    pg = derivatives.projected_gradient(xi, grad, lower, upper)
    # at lower pushing out: 0; pulled in: the gradient; interior small step: the gradient;
    # interior large step: distance to the bound; at upper pushing out: 0; pulled in: the gradient
    want = torch.tensor([0.0, -0.3, 0.1, 0.5, 0.0, 0.2], dtype=F64)
    torch.testing.assert_close(pg, want, rtol=0, atol=1e-15)


def test_projected_gradient_zero_at_kkt_point():
    lower = torch.tensor([-1.0, -1.0, -1.0, -1.0], dtype=F64)
    upper = torch.tensor([1.0, 1.0, 1.0, 1.0], dtype=F64)
    xi = torch.tensor([-1.0, 0.3, 1.0, -0.2], dtype=F64)
    grad = torch.tensor([4.0, 0.0, -2.5, 0.0], dtype=F64)
    assert float(derivatives.projected_gradient(xi, grad, lower, upper).abs().max()) == 0.0
    assert derivatives.active_set(xi, grad, lower, upper).tolist() == [True, False, True, False]
    # not a KKT point: moving the interior gradient off zero
    grad2 = grad.clone()
    grad2[1] = 1e-3
    assert float(derivatives.projected_gradient(xi, grad2, lower, upper).abs().max()) == pytest.approx(1e-3)


def test_projected_gradient_zero_at_box_minimum(panda):
    """At the minimiser of a separable quadratic over a box, the projected gradient vanishes."""
    B, T, d = 2, 4, 7
    g = torch.Generator().manual_seed(70)
    target = 3.0 * torch.randn(B, T, d, generator=g, dtype=F64)
    lower, upper = panda.lower.expand(T, d), panda.upper.expand(T, d)
    xi = torch.maximum(torch.minimum(target, upper), lower)
    grad = 2.0 * (xi - target)
    assert float(derivatives.projected_gradient(xi, grad, lower, upper).abs().max()) == 0.0
    act = derivatives.active_set(xi, grad, lower, upper)
    torch.testing.assert_close(act, (target < lower) | (target > upper), rtol=0, atol=0)


def test_band_cache_shared_by_take_and_follows_the_weights(panda):
    # The joint terms' band is computed once per weights and shared by the problem's take()
    # copies (a solver takes the running rows every step); a changed weight gives a new band.
    from torch_argmin.derivatives.structured import _band

    prob, xi, p = noisy_case("final-configuration", panda, 3, 8, seed=4)
    calls = []
    original = type(prob).band

    def counting(self):
        calls.append(1)
        return original(self)

    type(prob).band = counting
    try:
        band, q = _band(prob.take(torch.tensor([0, 2])))
        again, _ = _band(prob.take(torch.tensor([1])))
        assert len(calls) == 1 and again is band
        with torch.no_grad():
            prob.weights["rho_v"] *= 2.0
        changed, q2 = _band(prob.take(torch.tensor([1])))
        assert len(calls) == 2
        torch.testing.assert_close(changed, original(prob))
        assert not torch.equal(q2, q)
        converted = prob.to(dtype=torch.float32)  # another dtype: a cache of its own
        assert _band(converted)[1].dtype == torch.float32 and len(calls) == 3
    finally:
        type(prob).band = original


def test_a_user_problem_is_not_written_to_by_the_derivatives_cache():
    # a structured user problem gets its band cached beside it (by weak reference), no attribute set on it
    from torch_argmin.derivatives.structured import _band

    class Banded:
        T, dof = 4, 1
        dtype, device = torch.float64, torch.device("cpu")

        def band(self):
            return torch.ones(self.T, 4, dtype=self.dtype)

    prob = Banded()
    first, _ = _band(prob)
    again, _ = _band(prob)
    assert again is first and vars(prob) == {}
