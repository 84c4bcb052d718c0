"""``python -m experiments warm-start`` on a small case: the network's guess starts closer to the
optimum than the straight line (fewer Newton iterations on held-out tasks), the table, the jump
stream and the figure."""
from __future__ import annotations

import re
import statistics

import pytest
import torch

import robots
import torch_argmin as ta
from experiments import warm_start

pytest.importorskip("numba")


def test_the_network_learns_a_start_nearer_the_optimum_than_the_line():
    robot = robots.load("panda")
    problem, p, line = warm_start.tasks(robot, "final-position", 96, 12, 0)
    solved = ta.solve(problem, p, line)
    keep = solved.converged
    net = warm_start.WarmStartNet(problem, p[keep], hidden=64)
    torch.testing.assert_close(net.guess(p), problem.clip(problem.initial_guess(p)))  # untrained: the base
    losses = warm_start.train_supervised(net, p[keep], solved.xi[keep], 300, 64, 3e-3, 0)
    assert losses[-1] < 0.5 * losses[0]
    _, p_test, line_test = warm_start.tasks(robot, "final-position", 24, 12, 1)
    stats = warm_start.measure(problem, p_test, {"line": line_test, "net": net.guess(p_test)}, None, repeats=1)
    from_line, from_net = stats["line"], stats["net"]
    assert statistics.median(from_net.iters) < statistics.median(from_line.iters)
    assert sum(from_net.converged) >= 0.9 * len(from_net.converged)  # (a guess can also start in a bad basin)
    on_prior = warm_start.WarmStartNet(problem, p[keep], hidden=64, xi_train=solved.xi[keep])
    torch.testing.assert_close(on_prior.guess(p_test), problem.clip(warm_start.nearest(p[keep], solved.xi[keep], p_test)))
    base, _ = on_prior.base(p[keep][:5], torch.arange(5))  # trained leaving each task's own solution out
    assert not torch.equal(base, solved.xi[keep][:5])


def test_warm_start_prints_its_table_stream_and_figure(tmp_path, capsys):
    fig = tmp_path / "ws.png"
    assert warm_start.main(["--T", "10", "--train", "48", "--held-out", "6", "--steps", "30", "--fine-tune", "2",
                            "--batch", "16", "--stream", "3", "--figure", str(fig)]) == 0
    out = capsys.readouterr().out
    starts = [line.split("|")[1].strip() for line in out.splitlines() if re.match(r"\| (straight|nearest|network)", line)]
    assert starts == ["straight line", "nearest prior", "network (supervised)", "network (fine-tuned)",
                      "network on the nearest prior (supervised)", "network on the nearest prior (fine-tuned)"]
    jumps = [line for line in out.splitlines() if re.match(r"\| (Replanner|restart)", line)]
    assert len(jumps) == 4
    assert "saved); median B=1 time" in out and fig.stat().st_size > 10_000
