"""Tests of ``experiments.datasets`` and its task sampling (``experiments.sampling``): the goal's
dexterity measure against an independent computation, start points in reach, generation
deterministic for a seed and planner-like (shapes, bands, bounds, orientation, separation), the
npz round trip and its format version check, ``load_or_generate`` refusing a file made with other
settings, and the cold-start endpoints. Data sets are tiny (one prior, two or three perturbations
per band, T = 8).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from experiments import datasets, sampling

from ._reproduction import SMALL, T_SMALL


@pytest.fixture(scope="module")
def via_point_set(panda, one_thread):
    return datasets.generate("via-point", panda, **SMALL)


def _assert_same_dataset(a, b):
    assert (a.benchmark, a.seed, a.T, a.bounds) == (b.benchmark, b.seed, b.T, b.bounds)
    for k in ("xi_prior", "p_prior", "q_start", "q_goal"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k
    assert sorted(a.context) == sorted(b.context)
    for k in a.context:
        assert np.array_equal(a.context[k], b.context[k]), k
    assert sorted(a.bands) == sorted(b.bands)
    for band in a.bands:
        assert sorted(a.bands[band]) == sorted(b.bands[band])
        for k in a.bands[band]:
            assert np.array_equal(a.bands[band][k], b.bands[band][k]), (band, k)
    assert a.key() == b.key()


def test_goal_motion_is_the_least_joint_motion_that_holds_roll_and_pitch(panda):
    """goal_motion against an independent computation: for every direction u, the minimum-norm
    joint velocity with d position / dq v = u and d (roll, pitch) / dq v = 0 (autograd through fk
    and roll_pitch_yaw), from its KKT system, median over the same directions."""
    from torch_argmin.orientation import roll_pitch_yaw

    g = torch.Generator().manual_seed(5)
    q = panda.lower + (panda.upper - panda.lower) * (0.25 + 0.5 * torch.rand(4, panda.dof, generator=g,
                                                                            dtype=torch.float64))

    def task(qi):
        pose = panda.fk(qi[None])
        return torch.cat((pose.position[0], roll_pitch_yaw(pose.rotation)[0, :2]))

    u = sampling._sphere()
    assert torch.allclose(u.norm(dim=1), torch.ones(u.shape[0], dtype=torch.float64))
    d = panda.dof
    want = []
    for qi in q:
        jac = torch.autograd.functional.jacobian(task, qi)  # (5, d)
        kkt = torch.zeros(d + 5, d + 5, dtype=torch.float64)
        kkt[:d, :d] = torch.eye(d, dtype=torch.float64)
        kkt[:d, d:], kkt[d:, :d] = jac.T, jac
        rhs = torch.cat((torch.zeros(d, u.shape[0], dtype=torch.float64), u.T,
                         torch.zeros(2, u.shape[0], dtype=torch.float64)))
        v = torch.linalg.solve(kkt, rhs)[:d]  # min |v|^2 / 2 s.t. jac v = [u; 0]
        want.append(v.norm(dim=0).median())
    got = sampling.goal_motion(panda, q)
    assert got.shape == (4,)
    torch.testing.assert_close(got, torch.stack(want), rtol=1e-9, atol=0)


def test_goal_motion_is_infinite_where_the_constraints_cannot_be_met():
    """Fewer than 5 joints cannot move the end effector and hold roll and pitch: never dexterous."""
    class FourJoints:
        def jacobian(self, q):
            g = torch.Generator().manual_seed(0)
            return torch.randn(q.shape[0], 6, 4, generator=g, dtype=torch.float64)

    got = sampling.goal_motion(FourJoints(), torch.zeros(3, 4, dtype=torch.float64))
    assert torch.isinf(got).all()


def test_start_points_lie_in_reach_at_the_separation(panda):
    g = torch.Generator().manual_seed(1)
    lo, hi = sampling.problem_box(panda, T_SMALL, "paper")
    r_max = sampling.max_reach(panda)
    qg = sampling._draw_oriented(panda, 6, g, lo, hi, r_max)
    kept, xs = sampling._start_points(panda, qg, g, r_max)
    assert kept.shape[0] == xs.shape[0] >= 1 and xs.shape[1] == 3
    assert all(any(torch.equal(k, q) for q in qg) for k in kept)  # goals are kept, not changed
    sep = (panda.fk(kept).position - xs).norm(dim=1)
    assert bool(((sep >= sampling.SEPARATION[0]) & (sep <= sampling.SEPARATION[1])).all())
    assert bool(sampling._in_reach(panda, kept, xs, r_max).all())
    # no start point fits a reach of a few centimetres: every goal is dropped
    none, xs0 = sampling._start_points(panda, qg, g, 0.05)
    assert none.shape == (0, panda.dof) and xs0.shape == (0, 3)


def test_too_few_dexterous_goals_is_a_clear_error(panda, monkeypatch):
    monkeypatch.setattr(sampling, "goal_motion_limit", lambda robot, lo, hi: 0.0)
    monkeypatch.setattr(sampling, "_ENDPOINT_ROUNDS", 2)
    with pytest.raises(RuntimeError, match="outside the dexterous region"):
        datasets.generate("via-point", panda, **SMALL)


def test_generate_is_deterministic_for_a_seed(panda, via_point_set, monkeypatch):
    # the dexterity limit drawn again too (its reference draw has its own generator)
    monkeypatch.setattr(sampling, "_MOTION_LIMITS", {})
    again = datasets.generate("via-point", panda, **SMALL)
    _assert_same_dataset(again, via_point_set)
    other = datasets.generate("via-point", panda, **{**SMALL, "seed": 4})
    assert not np.array_equal(other.xi_prior, via_point_set.xi_prior)
    assert not np.array_equal(other.bands["small"]["p_target"], via_point_set.bands["small"]["p_target"])
    assert other.key() != via_point_set.key()


def test_via_point_set_shapes_and_band(panda, via_point_set):
    ds = via_point_set
    assert ds.benchmark == "via-point" and ds.seed == 3 and ds.T == T_SMALL
    assert ds.xi_prior.shape == (1, T_SMALL, 7) and ds.p_prior.shape == (1, 3)
    assert ds.q_start.shape == ds.q_goal.shape == (1, 7)
    assert sorted(ds.context) == ["q_start", "x_goal"]
    assert list(ds.bands) == ["small"]
    b = ds.bands["small"]
    assert b["prior"].tolist() == [0, 0]
    assert b["p_target"].shape == (2, 3) and b["displacement"].shape == (2,)
    lo, hi = datasets.BANDS["small"]
    assert np.all(b["displacement"] >= lo) and np.all(b["displacement"] < hi)
    # the via point moved by exactly the displacement
    moved = np.linalg.norm(b["p_target"] - ds.p_prior[b["prior"]], axis=1)
    np.testing.assert_allclose(moved, b["displacement"], rtol=0, atol=1e-12)
    # planner-like: start and goal inside the problem's bounds with the margin, on the target
    # orientation, end effectors 50-120 cm apart; the prior satisfies the orientation task and
    # touches a bound at no more than 2 way-points
    lo, hi = sampling.problem_box(panda, ds.T, ds.bounds)
    for q in (ds.q_start, ds.q_goal):
        q = torch.as_tensor(q)
        assert bool((q >= lo + sampling.MARGIN - 1e-9).all()) and bool((q <= hi - sampling.MARGIN + 1e-9).all())
        assert float(sampling.orientation_error(panda, q).max()) < 1e-2
    xs = panda.fk(torch.as_tensor(ds.q_start)).position
    xg = panda.fk(torch.as_tensor(ds.q_goal)).position
    sep = float((xs - xg).norm())
    assert 0.50 <= sep <= 1.20
    worst, touch = sampling.prior_quality(panda, torch.as_tensor(ds.xi_prior), lo, hi)
    assert float(worst.max()) <= sampling.MAX_ORIENTATION_ERROR and int(touch.max()) <= sampling.MAX_AT_BOUND
    assert set(ds.rejected) == {"goal dexterity", "not converged", "orientation", "at bound"}
    # the goal is in the dexterous region
    limit = sampling.goal_motion_limit(panda, lo, hi)
    assert float(sampling.goal_motion(panda, torch.as_tensor(ds.q_goal)).max()) <= limit
    np.testing.assert_allclose(ds.context["x_goal"], xg.numpy(), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(ds.context["q_start"], ds.q_start)


def test_final_position_bands_lie_inside_their_ranges(panda):
    ds = datasets.generate("final-position", panda, seed=3, priors=1, per_band=3, bands=("small", "medium"),
                           T=T_SMALL)
    assert sorted(ds.context) == ["x_start"]
    for band in ("small", "medium"):
        lo, hi = datasets.BANDS[band]
        b = ds.bands[band]
        assert np.all(b["displacement"] >= lo) and np.all(b["displacement"] < hi), band
        moved = np.linalg.norm(b["p_target"] - ds.p_prior[b["prior"]], axis=1)
        np.testing.assert_allclose(moved, b["displacement"], rtol=0, atol=1e-12)
    # the goal of the prior problem is the goal configuration's end effector
    xg = panda.fk(torch.as_tensor(ds.q_goal)).position.numpy()
    np.testing.assert_allclose(ds.p_prior, xg, rtol=0, atol=1e-12)


def test_final_configuration_targets(panda):
    """(A): p = (q_0, q_m'), q_m' an IK solution whose end effector moved by the displacement."""
    ds = datasets.generate("final-configuration", panda, seed=3, priors=1, per_band=2, bands=("small",),
                           T=T_SMALL)
    d = panda.dof
    b = ds.bands["small"]
    assert b["p_target"].shape == (2, 2 * d)
    np.testing.assert_array_equal(ds.p_prior, np.concatenate((ds.q_start, ds.q_goal), 1))
    np.testing.assert_array_equal(b["p_target"][:, :d], ds.q_start[b["prior"]])
    q_new = torch.as_tensor(b["p_target"][:, d:])
    moved = (panda.fk(q_new).position - panda.fk(torch.as_tensor(ds.q_goal[b["prior"]])).position).norm(dim=1)
    np.testing.assert_allclose(moved.numpy(), b["displacement"], rtol=0, atol=1e-12)
    lo, hi = datasets.BANDS["small"]
    assert np.all(b["displacement"] >= lo) and np.all(b["displacement"] <= hi)
    lower, upper = panda.lower.numpy(), panda.upper.numpy()
    assert np.all(q_new.numpy() >= lower - 1e-9) and np.all(q_new.numpy() <= upper + 1e-9)


def test_save_load_round_trip(tmp_path, via_point_set):
    path = tmp_path / "sub" / "via-point.npz"
    datasets.save(via_point_set, path)
    assert path.exists() and not list(path.parent.glob("*.tmp"))
    _assert_same_dataset(datasets.load(path), via_point_set)


def test_load_refuses_another_format_version(tmp_path, via_point_set):
    path = tmp_path / "via-point.npz"
    datasets.save(via_point_set, path)
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["format_version"] = np.array(datasets.FORMAT_VERSION + 1)
    bad = tmp_path / "future.npz"
    np.savez(bad, **arrays)
    with pytest.raises(ValueError, match="format version"):
        datasets.load(bad)


@pytest.mark.parametrize("change", [
    dict(seed=4), dict(T=T_SMALL + 1), dict(priors=2), dict(per_band=3), dict(bounds="urdf"),
    dict(benchmark="final-position"),
], ids=lambda c: ",".join(f"{k}={v}" for k, v in c.items()))
def test_load_or_generate_refuses_other_settings(tmp_path, panda, via_point_set, monkeypatch, change):
    path = tmp_path / "data" / "via-point.npz"
    datasets.save(via_point_set, path)
    before = path.read_bytes()

    def no_generation(*a, **k):
        raise AssertionError("load_or_generate generated a data set over an existing file")

    monkeypatch.setattr(datasets, "generate", no_generation)
    settings = dict(benchmark="via-point", seed=3, priors=1, per_band=2, bands=("small",), T=T_SMALL,
                    bounds="paper")
    # the same settings: the saved data set, not a new one
    _assert_same_dataset(datasets.load_or_generate(path, robot=panda, **settings), via_point_set)
    with pytest.raises(ValueError, match="Use another --out folder or delete the file"):
        datasets.load_or_generate(path, robot=panda, **{**settings, **change})
    assert path.read_bytes() == before  # never overwritten


def test_load_or_generate_generates_and_saves(tmp_path, panda, via_point_set):
    """No file yet: the data set is generated (the same as ``generate``'s) and saved."""
    path = tmp_path / "data" / "via-point.npz"
    ds = datasets.load_or_generate(path, "via-point", panda, 3, 1, 2, ("small",), T_SMALL, "paper")
    _assert_same_dataset(ds, via_point_set)
    _assert_same_dataset(datasets.load(path), via_point_set)


def test_cold_endpoints_are_deterministic_and_planner_like(panda):
    # the cold-start tasks come from a stream of their own, drawn as the priors' endpoints are
    qs, qg = sampling.endpoints(panda, 3, seed=0)
    qs2, qg2 = sampling.endpoints(panda, 3, seed=0)
    assert torch.equal(qs, qs2) and torch.equal(qg, qg2)
    assert qs.shape == qg.shape == (3, panda.dof)
    lo, hi = sampling.problem_box(panda, 2, "paper")
    for q in (qs, qg):
        assert bool((q >= lo + sampling.MARGIN - 1e-9).all() and (q <= hi - sampling.MARGIN + 1e-9).all())
        assert float(sampling.orientation_error(panda, q).max()) < 1e-2
    sep = (panda.fk(qs).position - panda.fk(qg).position).norm(dim=1)
    assert bool(((sep >= 0.5 - 5e-3) & (sep <= 1.2 + 5e-3)).all())
    assert float(sampling.goal_motion(panda, qg).max()) <= sampling.goal_motion_limit(panda, lo, hi)
    other, _ = sampling.endpoints(panda, 3, seed=1)
    assert not torch.equal(other, qs)
