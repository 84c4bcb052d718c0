"""Tests of the reproduction pipeline (``experiments``): metrics, data sets, runs and resuming.

1. ``experiments.metrics`` on hand-made trajectories whose answers are worked out here.
2. ``experiments.datasets``: generation is deterministic for a seed, the npz round trip, the format
   version check, and ``load_or_generate`` refusing a file made with other settings.
3. A tiny end-to-end ``reproduce`` run (one benchmark, two bands, T = 8) writes every file.
4. Resuming: an interrupted run ends with the results of an uninterrupted one; a cut SLSQP line,
   a deleted run file and a different seed in the same folder.

Everything is kept tiny (one prior, two perturbations per band, T = 8) so that the module runs
in about a minute on one core; torch runs on one thread for the whole module (the small batched
ops here are much slower with two threads when another process is busy).
"""
from __future__ import annotations

import csv
import json
import math
import shutil

import numpy as np
import pytest
import torch

import torch_argmin as ta
from _helpers import without_timing
from experiments import datasets, metrics, registry, reproduce

F64 = torch.float64
T_SMALL = 8
# A Panda configuration whose roll/pitch are far from the +-pi wrap of roll (checked below).
Q_CALM = (0.3, -0.2, 0.1, -1.8, 1.5, 1.2, -0.4)
BENCH = "final-position"
# The tiny reproduction of test 3; every run in this module derives from it.
RUN_ARGS = ["--benchmark", BENCH, "--bands", "small,medium", "--priors", "1", "--per-band", "2",
            "--slsqp-sample", "1", "--slsqp-bands", "small", "--latency-samples", "1", "--T", str(T_SMALL)]
PER_BAND = int(RUN_ARGS[RUN_ARGS.index("--per-band") + 1])
METHODS = tuple(registry.METHODS)  # the registry the runner, report and benches share
assert {"alg1-paper", "alg1-exact"} <= set(METHODS)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"




def _args(out, *extra, bands="small,medium"):
    args = list(RUN_ARGS)
    args[args.index("--bands") + 1] = bands
    return [*args, "--out", str(out), *extra]


@pytest.fixture(scope="module")
def reference_run(one_thread, tmp_path_factory):
    """One uninterrupted run with both bands and figures; tests copy it, never change it."""
    out = tmp_path_factory.mktemp("reference")
    assert reproduce.main(_args(out)) == 0
    return out


def _copy(src, dst):
    shutil.copytree(src, dst)
    return dst


# ------------------------------------------------------------------------------------------------
# helpers to compare two output folders
# ------------------------------------------------------------------------------------------------
_without_timing = without_timing


def _summary(out):
    return json.loads((out / "summary.json").read_text())


def _run_arrays(out, band):
    with np.load(out / "runs" / f"{BENCH}-{band}.npz", allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _slsqp_rows(out, band="small"):
    """The SLSQP rows that count: readable, and of the data set now in the folder (rows of an
    earlier data set, e.g. before bands were added, are ignored by the pipeline too)."""
    path = out / "runs" / f"{BENCH}-{band}-slsqp.jsonl"
    key = datasets.load(out / "data" / f"{BENCH}.npz").key()
    rows = []
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if row.get("key") == key:
            rows.append(row)
    return rows


def _assert_same_runs(out, ref, bands=("small", "medium")):
    """Run files hold the same arrays (timings aside), bit for bit."""
    for band in bands:
        a, r = _run_arrays(out, band), _run_arrays(ref, band)
        assert sorted(a) == sorted(r)
        for k in r:
            if k.endswith("/seconds") or k.endswith("/latency") or k.endswith("/seconds_each"):
                continue
            assert np.array_equal(a[k], r[k]), f"{band}: {k} differs"
        for k in ("newton/xi", "alg1-paper/xi"):  # the trajectories, named as the brief does
            np.testing.assert_allclose(a[k], r[k], rtol=0, atol=1e-12)


def _assert_same_results(out, ref):
    """Same summary (timings aside), same run arrays and same SLSQP samples as ``ref``."""
    s, r = _summary(out), _summary(ref)
    assert _without_timing(s["bands"]) == _without_timing(r["bands"])
    assert _without_timing(s["newton"]) == _without_timing(r["newton"])
    assert _without_timing(s["vs_slsqp"]) == _without_timing(r["vs_slsqp"])
    assert _without_timing(s["table1"]) == _without_timing(r["table1"])
    assert s["settings"] == r["settings"]
    _assert_same_runs(out, ref)
    rows, ref_rows = _slsqp_rows(out), _slsqp_rows(ref)
    strip = lambda rs: sorted(({k: v for k, v in x.items() if k != "seconds"} for x in rs),
                              key=lambda x: x["index"])
    assert strip(rows) == strip(ref_rows)


# ================================================================================================
# 1. metrics on hand-made trajectories
# ================================================================================================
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
    res = metrics.residual("final-position", panda, xi, x[:, -1] + OFFSETS)
    np.testing.assert_allclose(res.numpy(), [0.05, 0.1], rtol=0, atol=1e-13)
    # only q_T matters
    other = xi.clone()
    other[:, :-1] += 0.3
    np.testing.assert_allclose(metrics.residual("final-position", panda, other, x[:, -1] + OFFSETS).numpy(),
                               [0.05, 0.1], rtol=0, atol=1e-13)


@pytest.mark.parametrize("T", [T_SMALL, 7])
def test_residual_via_point_is_at_the_mid_way_point(panda, T):
    q = torch.tensor(Q_CALM, dtype=F64)
    xi = torch.stack([_ramp(q, [0.02, -0.01, 0.03, 0.02, -0.02, 0.01, 0.0], T),
                      _ramp(q, [-0.03, 0.02, 0.0, 0.01, 0.02, -0.02, 0.05], T)])
    mid = T // 2
    x_via = panda.fk(xi[:, mid]).position + OFFSETS
    res = metrics.residual("via-point", panda, xi, x_via)
    np.testing.assert_allclose(res.numpy(), [0.05, 0.1], rtol=0, atol=1e-13)
    # moving every other way-point changes nothing
    other = xi.clone()
    keep = torch.arange(T) != mid
    other[:, keep] -= 0.2
    np.testing.assert_allclose(metrics.residual("via-point", panda, other, x_via).numpy(), [0.05, 0.1],
                               rtol=0, atol=1e-13)


def test_residual_final_configuration_compares_fk_of_q_T_and_q_m(panda, trajectories):
    xi, x = trajectories
    d = panda.dof
    q_0 = torch.zeros(2, d, dtype=F64)  # far from everything: it must be ignored
    # q_m = q_T: nothing left
    p_target = torch.cat((q_0, xi[:, -1]), 1)
    res = metrics.residual("final-configuration", panda, xi, p_target)
    np.testing.assert_allclose(res.numpy(), [0.0, 0.0], rtol=0, atol=1e-14)
    # q_m elsewhere: the end-effector distance, computed directly
    q_m = xi[:, -1] + torch.tensor([0.1, -0.2, 0.0, 0.15, 0.0, 0.1, 0.4], dtype=F64)
    p_target = torch.cat((q_0, q_m), 1)
    expected = [float((panda.fk(xi[n, -1]).position - panda.fk(q_m[n]).position).norm()) for n in range(2)]
    assert min(expected) > 0.01
    res = metrics.residual("final-configuration", panda, xi, p_target)
    np.testing.assert_allclose(res.numpy(), expected, rtol=0, atol=1e-13)
    # q_0 does not enter
    p_other = torch.cat((q_0 + 0.5, q_m), 1)
    np.testing.assert_allclose(metrics.residual("final-configuration", panda, xi, p_other).numpy(), expected,
                               rtol=0, atol=1e-13)


def test_residual_unknown_benchmark(panda, trajectories):
    xi, x = trajectories
    with pytest.raises(ValueError, match="benchmark"):
        metrics.residual("final-velocity", panda, xi, x[:, -1])


def test_compare_residual_ratio(panda, trajectories):
    """compare(): res_a, res_r and their ratio, with res_a = 0.05 and 0.1 placed by hand."""
    xi_r, x = trajectories
    p_target = x[:, -1] + OFFSETS
    xi_a = xi_r.clone()
    xi_a[:, :-1] += 0.01  # a different trajectory with the same q_T: same residual
    out = metrics.compare("final-position", panda, xi_a, xi_r, p_target)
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
    out = metrics.compare("final-position", panda, xi_a, xi_r2, p_target)
    np.testing.assert_allclose(out["residual_ref"], res_r2.numpy(), rtol=0, atol=1e-13)
    np.testing.assert_allclose(out["residual_ratio"], np.array([0.05, 0.1]) / res_r2.numpy(), rtol=1e-12)
    np.testing.assert_allclose(out["smoothness_gap"], metrics.smoothness_gap(xi_a, xi_r2).numpy(), rtol=0,
                               atol=0)
    # an exact reference (res_r = 0) gives a huge ratio rather than inf or nan
    out = metrics.compare("final-position", panda, xi_a, xi_r, x[:, -1])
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
    torch.testing.assert_close(metrics.residual_authors("final-configuration", panda, xi, p_a),
                               torch.tensor([0.3, 0.2], dtype=F64), rtol=0, atol=1e-14)
    via = panda.fk(xi[:, T // 2]).position + torch.tensor([[0.01, -0.04, 0.02], [0.0, 0.0, -0.07]], dtype=F64)
    torch.testing.assert_close(metrics.residual_authors("via-point", panda, xi, via),
                               torch.tensor([0.04, 0.07], dtype=F64), rtol=0, atol=1e-14)
    goal = x[:, -1] + OFFSETS
    torch.testing.assert_close(metrics.residual_authors("final-position", panda, xi, goal),
                               metrics.residual("final-position", panda, xi, goal), rtol=0, atol=0)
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


# ================================================================================================
# 2. data sets
# ================================================================================================
SMALL = dict(seed=3, priors=1, per_band=2, bands=("small",), T=T_SMALL)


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

    u = datasets._sphere()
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
    got = datasets.goal_motion(panda, q)
    assert got.shape == (4,)
    torch.testing.assert_close(got, torch.stack(want), rtol=1e-9, atol=0)


def test_goal_motion_is_infinite_where_the_constraints_cannot_be_met():
    """Fewer than 5 joints cannot move the end effector and hold roll and pitch: never dexterous."""
    class FourJoints:
        def jacobian(self, q):
            g = torch.Generator().manual_seed(0)
            return torch.randn(q.shape[0], 6, 4, generator=g, dtype=torch.float64)

    got = datasets.goal_motion(FourJoints(), torch.zeros(3, 4, dtype=torch.float64))
    assert torch.isinf(got).all()


def test_start_points_lie_in_reach_at_the_separation(panda):
    g = torch.Generator().manual_seed(1)
    lo, hi = datasets.problem_box(panda, T_SMALL, "paper")
    r_max = datasets.max_reach(panda)
    qg = datasets._draw_oriented(panda, 6, g, lo, hi, r_max)
    kept, xs = datasets._start_points(panda, qg, g, r_max)
    assert kept.shape[0] == xs.shape[0] >= 1 and xs.shape[1] == 3
    assert all(any(torch.equal(k, q) for q in qg) for k in kept)  # goals are kept, not changed
    sep = (panda.fk(kept).position - xs).norm(dim=1)
    assert bool(((sep >= datasets._SEPARATION[0]) & (sep <= datasets._SEPARATION[1])).all())
    assert bool(datasets._in_reach(panda, kept, xs, r_max).all())
    # no start point fits a reach of a few centimetres: every goal is dropped
    none, xs0 = datasets._start_points(panda, qg, g, 0.05)
    assert none.shape == (0, panda.dof) and xs0.shape == (0, 3)


def test_too_few_dexterous_goals_is_a_clear_error(panda, monkeypatch):
    monkeypatch.setattr(datasets, "goal_motion_limit", lambda robot, lo, hi: 0.0)
    monkeypatch.setattr(datasets, "_ENDPOINT_ROUNDS", 2)
    with pytest.raises(RuntimeError, match="outside the dexterous region"):
        datasets.generate("via-point", panda, **SMALL)


def test_generate_is_deterministic_for_a_seed(panda, via_point_set, monkeypatch):
    # the dexterity limit drawn again too (its reference draw has its own generator)
    monkeypatch.setattr(datasets, "_MOTION_LIMITS", {})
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
    lo, hi = datasets.problem_box(panda, ds.T, ds.bounds)
    for q in (ds.q_start, ds.q_goal):
        q = torch.as_tensor(q)
        assert bool((q >= lo + datasets.MARGIN - 1e-9).all()) and bool((q <= hi - datasets.MARGIN + 1e-9).all())
        assert float(datasets.orientation_error(panda, q).max()) < 1e-2
    xs = panda.fk(torch.as_tensor(ds.q_start)).position
    xg = panda.fk(torch.as_tensor(ds.q_goal)).position
    sep = float((xs - xg).norm())
    assert 0.50 <= sep <= 1.20
    worst, touch = datasets.prior_quality(panda, torch.as_tensor(ds.xi_prior), lo, hi)
    assert float(worst.max()) <= datasets.MAX_ORIENTATION_ERROR and int(touch.max()) <= datasets.MAX_AT_BOUND
    assert set(ds.rejected) == {"goal dexterity", "not converged", "orientation", "at bound"}
    # the goal is in the dexterous region
    limit = datasets.goal_motion_limit(panda, lo, hi)
    assert float(datasets.goal_motion(panda, torch.as_tensor(ds.q_goal)).max()) <= limit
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


# ================================================================================================
# 3. a tiny end-to-end run
# ================================================================================================
def test_reproduce_writes_every_file(reference_run):
    out = reference_run
    for name in ("summary.md", "summary.json", "per_perturbation.csv", "data/final-position.npz",
                 "runs/final-position-small.npz", "runs/final-position-medium.npz",
                 "runs/final-position-small-slsqp.jsonl"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert not (out / "runs" / "final-position-medium-slsqp.jsonl").exists()  # --slsqp-bands small
    assert not list(out.rglob("*.tmp"))

    md = (out / "summary.md").read_text()
    assert "Table I analog" in md and "| final-position |" in md

    s = _summary(out)
    assert set(s) >= {"table1", "bands", "vs_slsqp", "newton", "settings"}
    t1 = s["table1"][BENCH]
    assert list(s["table1"]) == [BENCH]
    assert set(t1["methods"]) == set(METHODS)
    assert t1["n"] == 4 and t1["slsqp_n"] == 1 and t1["slsqp_s"] > 0
    assert t1["paper"] == registry.PAPER[BENCH]
    for m in METHODS:
        row = t1["methods"][m]
        for k in metrics.THRESHOLDS:
            assert 0.0 <= row[k] <= 100.0
        assert row["latency_s"] > 0 and row["batched_s_per_adaptation"] > 0
    assert set(s["bands"][BENCH]) == {"small", "medium"}
    assert all(s["bands"][BENCH][b][m]["n"] == 2 for b in ("small", "medium") for m in METHODS)
    assert set(s["vs_slsqp"][BENCH]) == {*METHODS, "newton"}
    assert all(v["n"] == 1 for v in s["vs_slsqp"][BENCH].values())
    settings = dict(s["settings"][BENCH])
    assert set(settings.pop("priors_rejected")) == {"goal dexterity", "not converged", "orientation", "at bound"}
    assert settings == {"priors": 1, "T": T_SMALL, "seed": 0, "per_band": 2, "bands": ["small", "medium"],
                        "direction": "random"}

    ds = datasets.load(out / "data" / "final-position.npz")
    assert ds.benchmark == BENCH and ds.seed == 0 and ds.T == T_SMALL and sorted(ds.bands) == ["medium", "small"]
    run = _run_arrays(out, "small")
    assert str(run["key"]) == ds.key() and int(run["n"]) == 2
    for m in ("newton", *METHODS):
        assert run[f"{m}/xi"].shape == (2, T_SMALL, 7)
    rows = _slsqp_rows(out)
    assert [r["index"] for r in rows] == [0] and rows[0]["key"] == ds.key()
    assert len(rows[0]["xi"]) == T_SMALL * 7


def test_reproduce_csv_rows(reference_run, panda):
    with open(reference_run / "per_perturbation.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    against_newton = [r for r in rows if r["reference"] == "newton"]
    against_slsqp = [r for r in rows if r["reference"] == "slsqp"]
    got = sorted((r["method"], r["band"], int(r["index"])) for r in against_newton)
    assert got == sorted((m, b, i) for m in METHODS for b in ("small", "medium") for i in range(2))
    assert sorted(r["method"] for r in against_slsqp) == sorted((*METHODS, "newton"))
    assert {(r["band"], r["index"]) for r in against_slsqp} == {("small", "0")}
    # the CSV's numbers are the metrics of the saved trajectories
    ds = datasets.load(reference_run / "data" / "final-position.npz")
    run = _run_arrays(reference_run, "medium")
    m = metrics.compare(BENCH, panda, torch.as_tensor(run["alg1-paper/xi"]), torch.as_tensor(run["newton/xi"]),
                        torch.as_tensor(ds.bands["medium"]["p_target"]))
    for r in against_newton:
        if r["method"] == "alg1-paper" and r["band"] == "medium":
            i = int(r["index"])
            for k in ("orientation_gap", "residual", "residual_ref", "residual_ratio", "smoothness_gap"):
                assert math.isclose(float(r[k]), m[k][i], rel_tol=1e-5, abs_tol=1e-12), k
            assert math.isclose(float(r["displacement_m"]), ds.bands["medium"]["displacement"][i], abs_tol=1e-6)


def test_reproduce_draws_three_figures(reference_run):
    import matplotlib.image as mpimg

    figs = sorted(p.name for p in (reference_run / "figures").iterdir())
    assert figs == ["final-position-histograms-medium.png", "final-position-paths.png",
                    "final-position-quartiles.png"]
    for name in figs:
        data = (reference_run / "figures" / name).read_bytes()
        assert len(data) > 1000 and data[:8] == PNG_MAGIC, name
    img = mpimg.imread(reference_run / "figures" / "final-position-quartiles.png")
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100


def test_reproduce_no_figures(reference_run, tmp_path):
    out = _copy(reference_run, tmp_path / "out")
    shutil.rmtree(out / "figures")
    (out / "summary.md").unlink()
    assert reproduce.main(_args(out, "--no-figures")) == 0
    assert (out / "summary.md").is_file()
    assert not (out / "figures").exists()
    _assert_same_results(out, reference_run)


# ================================================================================================
# 4. resuming
# ================================================================================================
def test_resume_after_a_kill_between_bands(reference_run, tmp_path, monkeypatch):
    """Ctrl-C while the medium band runs: main returns 130; the same command then finishes with the
    results of the uninterrupted run."""
    out = tmp_path / "out"
    real = reproduce.run_band

    def killed_on_medium(ds, band, *a, **k):
        if band == "medium":
            raise KeyboardInterrupt
        return real(ds, band, *a, **k)

    monkeypatch.setattr(reproduce, "run_band", killed_on_medium)
    assert reproduce.main(_args(out, "--no-figures")) == 130
    assert (out / "runs" / "final-position-small.npz").exists()
    assert not (out / "runs" / "final-position-medium.npz").exists()
    assert not list(out.rglob("*.tmp"))
    small_before = (out / "runs" / "final-position-small.npz").read_bytes()
    monkeypatch.setattr(reproduce, "run_band", real)

    calls = []
    monkeypatch.setattr(reproduce, "run_band", lambda ds, band, *a, **k: calls.append(band) or real(ds, band, *a, **k))
    assert reproduce.main(_args(out, "--no-figures")) == 0
    assert calls == ["medium"]  # the finished band is not redone
    assert (out / "runs" / "final-position-small.npz").read_bytes() == small_before
    _assert_same_results(out, reference_run)


def test_resume_adding_a_band(reference_run, tmp_path):
    """``--bands small`` first, then ``--bands small,medium`` into the same folder."""
    out = tmp_path / "out"
    assert reproduce.main(_args(out, "--no-figures", bands="small")) == 0
    assert _summary(out)["settings"][BENCH]["bands"] == ["small"]
    assert reproduce.main(_args(out, "--no-figures")) == 0
    _assert_same_results(out, reference_run)


def test_resume_ignores_a_cut_slsqp_line(reference_run, tmp_path):
    """A line cut by a kill after the finished samples: ignored, nothing redone, same results."""
    out = _copy(reference_run, tmp_path / "out")
    jl = out / "runs" / "final-position-small-slsqp.jsonl"
    whole = jl.read_text()
    with open(jl, "a") as fh:
        fh.write(whole[: len(whole) // 3])  # half a row, no newline: the writer died mid-line
    assert reproduce.main(_args(out, "--no-figures")) == 0
    assert jl.read_text().startswith(whole)
    _assert_same_results(out, reference_run)


def test_resume_redoes_an_slsqp_sample_cut_mid_line(reference_run, tmp_path):
    """The kill hit while the only SLSQP row was written: the rerun redoes it and counts it."""
    out = _copy(reference_run, tmp_path / "out")
    jl = out / "runs" / "final-position-small-slsqp.jsonl"
    whole = jl.read_text()
    jl.write_text(whole[: len(whole) // 2])
    assert reproduce.main(_args(out, "--no-figures")) == 0
    assert [r["index"] for r in _slsqp_rows(out)] == [0]
    assert _summary(out)["table1"][BENCH]["slsqp_n"] == 1
    _assert_same_results(out, reference_run)


@pytest.mark.parametrize("band", ["small", "medium"])
def test_resume_recreates_a_deleted_run_file(reference_run, tmp_path, band):
    out = _copy(reference_run, tmp_path / "out")
    jl = out / "runs" / "final-position-small-slsqp.jsonl"
    slsqp_before = jl.read_bytes()
    other = "medium" if band == "small" else "small"
    other_before = (out / "runs" / f"{BENCH}-{other}.npz").read_bytes()
    (out / "runs" / f"{BENCH}-{band}.npz").unlink()
    assert reproduce.main(_args(out, "--no-figures")) == 0
    assert (out / "runs" / f"{BENCH}-{band}.npz").is_file()
    assert (out / "runs" / f"{BENCH}-{other}.npz").read_bytes() == other_before  # untouched
    assert jl.read_bytes() == slsqp_before  # the SLSQP sample is still valid: not redone
    _assert_same_results(out, reference_run)


def test_rerun_with_another_seed_refuses_to_mix(reference_run, tmp_path):
    out = _copy(reference_run, tmp_path / "out")
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(ValueError, match=r"'seed': \(0, 1\).*another --out folder"):
        reproduce.main(_args(out, "--no-figures", "--seed", "1"))
    after = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before  # nothing written, nothing mixed


def test_figure_limits_end_on_labelled_ticks():
    # the time axis of the time-vs-gap figure ends on 1, 2, 5 x 10^k (its labelled ticks)
    from experiments.bench_adapt import _nice_limits

    assert _nice_limits(2.3, 61.0) == (2.0, 100.0)
    assert _nice_limits(1.0, 5.0) == (1.0, 5.0)
    assert _nice_limits(0.37, 0.9) == pytest.approx((0.2, 1.0))
    assert _nice_limits(11.0, 19.0) == (10.0, 20.0)


def test_bench_adapt_table_and_figure(reference_run, tmp_path, capsys):
    # The bench on the tiny run's data: every method of the registry beside IPOPT and Newton,
    # the targets table, the variants table and a figure.
    from experiments import bench_adapt

    assert bench_adapt.main(["--data", str(reference_run / "data"), "--benchmark", BENCH, "--bands", "medium",
                             "--sample", "1", "--figures", str(tmp_path), "--no-jit"]) == 0
    out = capsys.readouterr().out
    for name in ("IPOPT re-solve", "Newton re-solve", *METHODS):
        assert f"| {BENCH} | medium | {name} " in out, name
        if name != "IPOPT re-solve":  # every method on the torch engine too
            assert f"| {BENCH} | medium | {name}{bench_adapt.TORCH_TAG} " in out, name
    assert "IPOPT-JIT" not in out
    assert "faithful B=1 ms" in out and "exact gap <= 1e-6 %" in out and "| passes" in out
    # IPOPT's median over the B=1 sample (the B=1 ratios' reference) beside its band median: the
    # B=1 ratios are against the former, as printed in the main table's IPOPT row
    lines = out.splitlines()
    target = [line for line in lines if line.startswith(f"| {BENCH} | medium | ") and " / " in line][0]
    cells = [c.strip() for c in target.split("|")]
    sample_ms, band_ms = (float(v) for v in cells[3].split("/"))
    ipopt_row = [c.strip() for c in [line for line in lines if line.startswith(f"| {BENCH} | medium | IPOPT re-solve ")][0].split("|")]
    assert float(ipopt_row[4]) == sample_ms and float(ipopt_row[6]) == pytest.approx(band_ms, abs=0.06)
    faithful_ms, ratio = cells[4].split()
    assert float(ratio.strip("()")) == pytest.approx(float(faithful_ms) / sample_ms * 3, abs=0.01 + 0.01 * float(ratio.strip("()")))
    fig = tmp_path / f"time-vs-gap-{BENCH}.png"
    assert fig.read_bytes()[:8] == PNG_MAGIC
    # the exact adaptation reaches the best re-solve on these two problems
    row = [line for line in out.splitlines() if line.startswith(f"| {BENCH} | medium | alg1-exact ")][0]
    assert row.split("|")[8].strip() == "100.0"
    # candidates scored: 20 per step for the faithful line search, "-" for the re-solves
    faithful = [line for line in out.splitlines() if line.startswith(f"| {BENCH} | medium | alg1-paper ")][0]
    k = float(faithful.split("|")[12])
    assert k >= 20 and round(k * PER_BAND) % 20 == 0, faithful
    ipopt = [line for line in out.splitlines() if line.startswith(f"| {BENCH} | medium | IPOPT re-solve ")][0]
    assert ipopt.split("|")[12].strip() == "-"


def test_every_arm_gets_its_task_orientation_and_bounds():
    # the benchmarks' problems take each arm's task orientation (torch_argmin.tasks) and its
    # bounds: the paper's for the Panda, the URDF's otherwise
    import robots
    from torch_argmin import tasks

    assert registry.bounds(robots.load("panda")) == "paper"
    for name in registry.ARMS:
        robot = robots.load(name)
        prob = registry.context_problem("final-configuration", robot, 8, registry.bounds(robot), {})
        assert (float(prob.roll), float(prob.pitch)) == tasks.task_orientation(robot)
        assert name == "panda" or registry.bounds(robot) == "urdf"


def test_cold_endpoints_are_deterministic_and_planner_like(panda):
    # the cold-start tasks come from a stream of their own, drawn as the priors' endpoints are
    qs, qg = datasets.endpoints(panda, 3, seed=0)
    qs2, qg2 = datasets.endpoints(panda, 3, seed=0)
    assert torch.equal(qs, qs2) and torch.equal(qg, qg2)
    assert qs.shape == qg.shape == (3, panda.dof)
    lo, hi = datasets.problem_box(panda, 2, "paper")
    for q in (qs, qg):
        assert bool((q >= lo + datasets.MARGIN - 1e-9).all() and (q <= hi - datasets.MARGIN + 1e-9).all())
        assert float(datasets.orientation_error(panda, q).max()) < 1e-2
    sep = (panda.fk(qs).position - panda.fk(qg).position).norm(dim=1)
    assert bool(((sep >= 0.5 - 5e-3) & (sep <= 1.2 + 5e-3)).all())
    assert float(datasets.goal_motion(panda, qg).max()) <= datasets.goal_motion_limit(panda, lo, hi)
    other, _ = datasets.endpoints(panda, 3, seed=1)
    assert not torch.equal(other, qs)


def test_bench_solve_warm_rows(panda, tmp_path):
    # the warm table on tiny data sets of every benchmark: IPOPT, Newton (B=1 and batched) and
    # SLSQP on the same perturbation, each row with its counts, the target row with both shares
    pytest.importorskip("casadi")
    from experiments import bench_solve

    for bench in datasets.BENCHMARKS:
        datasets.save(datasets.generate(bench, panda, **SMALL), tmp_path / f"{bench}.npz")
    rows, ratios, engines = bench_solve.run(tmp_path, ["small"], slsqp=1, limit=1, jit=False)
    assert [r[:3] for r in rows] == [[b, "small", 1] for b in datasets.BENCHMARKS]
    heads = bench_solve.ENGINE_HEADERS
    for row in engines:  # both engines, the same iterations; no JIT IPOPT asked for
        cell = dict(zip(heads, row))
        assert cell["same iterations"] == "1/1" and cell["IPOPT-JIT ms"] == "-", cell
        assert float(cell["compiled B=1 ms"]) > 0 and float(cell["torch ms/iter"]) > 0
        assert float(cell["max |xi diff| (converged)"]) <= 1e-7 and float(cell["compiled evaluation us"]) > 0
    for row in rows:
        assert row[5] == row[8] == row[12] == "1/1" and row[13] == 0, row  # IPOPT, Newton, batched at the best
        assert int(row[15]) >= 2, row  # SLSQP's iterations (it starts off the optimum)
        gap = float(row[17])
        assert gap >= -1e-8, row  # no lower than the best of Newton and IPOPT
        assert row[16] == ("1/1" if gap <= 1e-8 else "0/1"), row  # at the best: judged on its cost
    for row, r in zip(rows, ratios):
        assert r[4] == ("100.0 % (within 30)" if int(row[7]) <= 30 else "0.0 % (within 30)") and r[5] == "0.0 %", r
        # IPOPT's share on the same test, from its own iteration count
        assert r[6] == ("100.0 % (within 30)" if int(row[4]) <= 30 else "0.0 % (within 30)"), (row, r)


def test_bench_solve_cold_rows(panda):
    # cold solves from the straight line, every benchmark: Newton (B=1 and batched) and IPOPT
    # reach the same optimum on these small tasks, and the target row reports the share
    from experiments import bench_solve

    rows, ratios = bench_solve.run_cold(panda, 2, T=T_SMALL)
    assert [r[0] for r in rows] == list(datasets.BENCHMARKS)
    for row in rows:
        n = row[1]
        assert n == 2 and row[4] == "2/2" and row[8] == "2/2" and row[11] == "2/2" and row[12] == 0, row
        assert row[7] in range(1, 101)  # the largest iteration count, within the cap
    for r in ratios:
        assert r[1] == "cold" and r[4] == "100.0 % (within 100)" and r[5] == "0.0 %"
        assert r[6] == "100.0 % (within 100)"  # IPOPT's share on the same test
