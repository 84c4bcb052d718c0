"""The README's usage example runs and does what it says."""
from __future__ import annotations

import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_blocks():
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_commands_at_top():
    head = README.read_text().splitlines()[:20]
    text = "\n".join(head)
    assert "pip install torch==2.13.0 -e '.[baselines]' && python -m experiments reproduce --quick" in text
    assert "pip install torch==2.13.0 -e '.[test]' && pytest -q" in text


def test_readme_example_runs(capsys):
    blocks = _python_blocks()
    assert blocks, "README has no python example"
    scope: dict = {}
    exec(compile(blocks[0], str(README), "exec"), scope)
    prior, adapted, p_req = scope["prior"], scope["adapted"], scope["p_req"]
    assert prior.status == ["converged"]
    assert adapted.cost[0] <= scope["problem"].cost(prior.xi, scope["p_new"])[0]
    assert p_req.grad is not None and p_req.grad.shape == (1, 14)
    assert bool(p_req.grad.abs().sum() > 0)


def test_readme_replanning_example_runs(capsys):
    blocks = _python_blocks()
    scope: dict = {}
    exec(compile(blocks[0], str(README), "exec"), scope)
    exec(compile(next(b for b in blocks if "Replanner" in b), str(README), "exec"), scope)
    rp = scope["rp"]
    assert rp.updates == 50 and rp.last.status == ["converged"] and bool(rp.last.ok.all())
    assert torch.allclose(rp.p, scope["p"] + 50 * scope["step"])
    assert scope["exact"].stop_reason == ["converged"]


def test_readme_custom_problem_example_runs(capsys):
    block = next(b for b in _python_blocks() if "class Ridge(nn.Module)" in b)
    scope: dict = {}
    exec(compile(block, str(README), "exec"), scope)
    assert scope["loss"].item() < 0.5 * scope["first"]  # the model learnt through the layer
    xi = scope["model"](scope["x"])
    assert bool((xi.abs() >= 0.5 - 1e-9).any()) and bool((xi.abs() < 0.5 - 1e-3).any())  # bounds active and not
    assert scope["model"].argmin.problem.log_lam.grad is not None
    assert capsys.readouterr().out.strip().endswith("True")  # gradcheck


def test_readme_composition_example_runs(capsys):
    blocks = _python_blocks()
    scope: dict = {}
    exec(compile(blocks[0], str(README), "exec"), scope)
    exec(compile(next(b for b in blocks if "tr.SphereObstacles" in b), str(README), "exec"), scope)
    free, around, exact, problem_o = scope["free"], scope["around"], scope["exact"], scope["problem_o"]
    assert free.info["engine"] == "compiled" and around.info["engine"] == "compiled"
    assert around.status == ["converged"] and exact.stop_reason == ["converged"]
    assert float(problem_o.clearance(free.xi, scope["p_o"])) < -0.01
    assert float(problem_o.clearance(around.xi, scope["p_o"])) >= -0.002
    assert scope["p_req"].grad is not None and bool(scope["p_req"].grad[:, 3:].abs().sum() > 0)


def test_readme_learning_example_runs(capsys):
    blocks = _python_blocks()
    scope: dict = {}
    exec(compile(blocks[0], str(README), "exec"), scope)
    exec(compile(next(b for b in blocks if "rho_o = nn.Parameter" in b), str(README), "exec"), scope)
    rho_o, layer = scope["rho_o"], scope["layer"]
    assert [n for n, _ in layer.named_parameters()] == ["problem.weight:rho_o"]
    assert abs(rho_o.item() - 200.0) < 40.0  # learnt from 1000 towards the hidden 200
    assert "(hidden 200)" in capsys.readouterr().out
