"""The fourth benchmark, ``via-point-obstacle`` (``experiments.obstacle_task``): its problem (the
via-point terms plus a sphere obstacle, compiled), the obstacle placed beside a trajectory at the
clearance asked, its data set (priors optimal with the obstacle, clearing it by the margin plus 2
cm; perturbations moving the via point and the obstacle by the band's distance), the registry and
the metrics' clearance, and the report's obstacle section on a tiny reproduction."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import torch_argmin as ta
from experiments import datasets, metrics, registry, reproduce
from experiments.obstacle_task import CLEARANCE, MARGIN, ViaPointObstacle, beside

from ._reproduction import T_SMALL

BENCH = "via-point-obstacle"


@pytest.fixture(scope="module")
def obstacle_set(panda, one_thread):
    return datasets.generate(BENCH, panda, seed=2, priors=2, per_band=4, bands=("small", "medium"), T=T_SMALL)


def test_the_problem_is_the_via_point_terms_and_an_obstacle_on_the_compiled_engine(panda):
    from experiments._problems import make_problem

    problem, p, line = make_problem(BENCH, panda, 2, seed=1, T=T_SMALL)
    assert isinstance(problem, ViaPointObstacle) and registry.benchmark_of(problem) == BENCH
    assert list(problem.terms) == ["smoothness", "start", "orientation", "goal", "via", "obstacle"]
    assert problem.param_dim == 6 and problem.why_not_compiled() is None
    assert problem.terms["via"].columns == slice(3, 6) and problem.terms["obstacle"].columns == slice(0, 3)
    assert bool(torch.isfinite(p).all())  # (task_problem places the obstacle beside the straight line)
    torch.testing.assert_close(registry.target(problem, p), p[:, 3:])  # the task's target: the via point
    res = ta.solve(problem, p, line)
    assert res.info["engine"] == "compiled" and bool(res.converged.all())
    with pytest.raises(AttributeError, match="radius: fixed at construction"):
        problem.radius = 0.1
    assert "rho_c" in problem.weights
    # the via-point preset's weights are the paper's (ViaPoint.WEIGHTS), the obstacle's its own
    assert {k: float(v) for k, v in problem.weights.items() if k != "rho_c"} == {
        k: float(v) for k, v in ta.ViaPoint(panda, problem.context["q_start"], problem.context["x_goal"],
                                            T=T_SMALL).weights.items()}


def test_beside_places_the_obstacle_at_the_clearance_asked(panda):
    from experiments._problems import make_problem

    problem, p, line = make_problem(BENCH, panda, 3, seed=4, T=T_SMALL)
    for gen, clearance in ((None, CLEARANCE), (torch.Generator().manual_seed(0), 0.05)):
        centre = beside(problem, line, p[:, 3:], gen, clearance)
        got = problem.clearance(line, torch.cat((centre, p[:, 3:]), 1))
        torch.testing.assert_close(got, torch.full_like(got, MARGIN + clearance), rtol=0, atol=2e-4)


def test_its_data_set_priors_clear_the_obstacle_and_perturbations_move_both(panda, obstacle_set):
    ds = obstacle_set
    assert ds.benchmark == BENCH and ds.p_prior.shape == (2, 6) and sorted(ds.context) == ["q_start", "x_goal"]
    problem = ds.problem(panda)
    xi, p = torch.as_tensor(ds.xi_prior), torch.as_tensor(ds.p_prior)
    torch.testing.assert_close(problem.clearance(xi, p), torch.full((2,), MARGIN + CLEARANCE, dtype=xi.dtype),
                               rtol=0, atol=2e-4)
    res = ta.solve(problem, p, xi, max_iters=0)
    assert bool(res.converged.all())  # optimal with the obstacle (the hinge does not act there)
    for band in ("small", "medium"):
        lo, hi = datasets.BANDS[band]
        b = ds.bands[band]
        via = np.linalg.norm(b["p_target"][:, 3:] - ds.p_prior[b["prior"]][:, 3:], axis=1)
        obstacle = np.linalg.norm(b["p_target"][:, :3] - ds.p_prior[b["prior"]][:, :3], axis=1)
        np.testing.assert_allclose(via, b["displacement"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(obstacle, b["displacement"], rtol=0, atol=1e-12)
        assert np.all((lo <= b["displacement"]) & (b["displacement"] < hi))
        # in directions of their own
        assert not np.allclose(b["p_target"][:, :3] - ds.p_prior[b["prior"]][:, :3],
                               b["p_target"][:, 3:] - ds.p_prior[b["prior"]][:, 3:])
    again = datasets.generate(BENCH, panda, seed=2, priors=2, per_band=4, bands=("small", "medium"), T=T_SMALL)
    assert again.key() == ds.key() and again.band_key("medium") == ds.band_key("medium")


def test_the_metrics_add_the_clearance_for_the_obstacle_benchmark_only(panda, obstacle_set):
    problem, xi_prior, p_prior, p_target = obstacle_set.inputs("medium", panda)
    m = metrics.compare(problem, xi_prior, xi_prior, p_target)
    np.testing.assert_allclose(m["clearance"], problem.clearance(xi_prior, p_target).numpy())
    np.testing.assert_array_equal(m["clearance"], m["clearance_ref"])
    via = datasets.generate("via-point", panda, seed=2, priors=1, per_band=2, bands=("small",), T=T_SMALL)
    pv, xv, _, tv = via.inputs("small", panda)
    assert "clearance" not in metrics.compare(pv, xv, xv, tv)


def test_a_tiny_reproduction_reports_the_obstacle_section(tmp_path):
    out = tmp_path / "run"
    assert reproduce.main(["--benchmark", BENCH, "--bands", "medium", "--priors", "1", "--per-band", "3",
                           "--slsqp-sample", "0", "--latency-samples", "1", "--T", str(T_SMALL), "--out", str(out),
                           "--no-figures"]) == 0
    md = (out / "summary.md").read_text()
    assert "## Obstacles: clearance and optimality" in md
    rows = [line for line in md.splitlines() if line.startswith(f"| {BENCH} | medium |") and "%" in line
            and ("alg1-exact" in line or "Newton re-solve" in line)]
    assert len(rows) >= 2
    exact = next(r for r in md.splitlines() if r.startswith(f"| {BENCH} | medium | alg1-exact |") and
                 r.count("|") == 8)
    assert exact.strip().endswith("100.0 % |")  # the exact adaptation at the re-solve's cost


def test_an_obstacle_that_cannot_be_pushed_clear_tries_other_directions_then_says_so(panda, monkeypatch):
    from experiments import obstacle_task
    from experiments._problems import make_problem

    problem, p, line = make_problem(BENCH, panda, 6, seed=4, T=T_SMALL)
    monkeypatch.setattr(obstacle_task, "PLACE_ROUNDS", 4)  # too few pushes for some rows' first direction
    centre = beside(problem, line, p[:, 3:], None, 0.05)
    got = problem.clearance(line, torch.cat((centre, p[:, 3:]), 1))
    torch.testing.assert_close(got, torch.full_like(got, MARGIN + 0.05), rtol=0, atol=1e-3)
    monkeypatch.setattr(obstacle_task, "PLACE_ROUNDS", 0)  # no push at all: no direction gets there
    with pytest.raises(RuntimeError, match=r"could not be placed 80 mm clear of trajectories \[.*\] in 4 directions"):
        beside(problem, line, p[:, 3:], None, 0.05)
