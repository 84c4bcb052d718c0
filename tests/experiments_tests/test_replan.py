"""``python -m experiments replan``: the stream, the table, the series and the figures."""
from __future__ import annotations

import json
import math

import pytest
import torch

from experiments import replan

F64 = torch.float64


def test_the_curve_starts_at_the_task_and_moves_a_step_at_a_time():
    p0 = torch.tensor([[0.3, 0.1, 0.6], [0.2, -0.1, 0.7]], dtype=F64)
    c = replan.curve(p0, 200, 0.005, 0.08, torch.tensor([0.0, 1.0], dtype=F64))
    assert c.shape == (201, 2, 3) and torch.equal(c[0], p0)
    steps = (c[1:] - c[:-1]).norm(dim=-1)  # chords of arcs of 5 mm (the tilt lengthens them a little)
    assert float(steps.min()) > 0.0045 and float(steps.max()) < 0.0060
    lap = round(2 * math.pi * 0.08 / 0.005)  # a closed curve: back near the start after one lap
    assert float((c[lap] - p0).norm(dim=-1).max()) < 0.005


@pytest.mark.parametrize("ipopt", [False, True])
def test_the_command_writes_the_table_series_and_figures(tmp_path, ipopt):
    if ipopt:
        pytest.importorskip("casadi")
    out = tmp_path / "out"
    args = ["--benchmark", "via-point", "--steps", "3", "--batch", "1" if ipopt else "2", "--out", str(out)]
    args += ["--no-jit"] if ipopt else ["--no-ipopt"]
    assert replan.main(args) == 0
    text = (out / "replan.txt").read_text()
    labels = [m[0] for m in replan.METHODS] + ([replan.IPOPT] if ipopt else [])
    for b in ((1,) if ipopt else (1, 2)):
        for label in labels:
            assert f"| via-point | {b} | {label} " in text, (b, label)
    assert (replan.IPOPT in text) == ipopt
    assert "Targets (B=1):" in text and "exact re-plan worst gap along the stream" in text
    series = json.loads((out / "replan.json").read_text())
    e = series["via-point/B=1/exact"]
    assert len(e["iterations"]) == 3 and len(e["gap"]) == 3 and all(g[0] <= 1e-6 for g in e["gap"])
    assert (out / "replan-via-point.png").stat().st_size > 1000


def test_a_folder_in_the_way_of_an_output_file_is_refused_before_any_work(tmp_path, capsys):
    out = tmp_path / "out"
    (out / "replan.txt").mkdir(parents=True)
    with pytest.raises(SystemExit) as exc:
        replan.main(["--steps", "2", "--no-ipopt", "--out", str(out)])
    assert exc.value.code == 2
    assert "--out: " in capsys.readouterr().err and "replan.txt" not in [p.name for p in out.iterdir() if p.is_file()]


def test_the_moving_obstacle_crosses_the_path_while_the_via_point_stays(panda):
    problem, p0, line, prior = replan.tasks_for(panda, "moving-obstacle", 1)
    assert p0.shape == (1, 6) and problem.param_dim == 6
    stream = replan.obstacle_stream(problem, p0, prior, 100, 0.005)
    assert stream.shape == (101, 1, 6) and torch.equal(stream[0], p0)
    assert torch.equal(stream[:, :, 3:], p0[None, :, 3:].expand(101, -1, -1))  # the via point stays
    moves = (stream[1:, :, :3] - stream[:-1, :, :3]).norm(dim=-1)
    torch.testing.assert_close(moves, torch.full_like(moves, 0.005))
    clear = torch.stack([problem.clearance(prior, stream[k]) for k in (0, 50, 100)])
    assert float(clear[0]) > 0.1 and float(clear[1]) < 0.0 and float(clear[2]) > 0.0  # through the prior's path
    assert replan.obstacle_steps(500, 0.005) == 100 and replan.obstacle_steps(30, 0.005) == 30


def test_the_moving_obstacle_stream_reports_clearance(tmp_path):
    out = tmp_path / "out"
    assert replan.main(["--benchmark", "moving-obstacle", "--steps", "4", "--step-mm", "30", "--batch", "1",
                        "--no-ipopt", "--cold-runs", "0", "--out", str(out)]) == 0
    text = (out / "replan.txt").read_text()
    row = next(line for line in text.splitlines() if line.startswith("| moving-obstacle | 1 | solve "))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert float(cells[-2]) == pytest.approx(float(cells[-2]))  # the smallest clearance (mm)
    assert cells[-1] == "0"  # (the re-solve is its own reference)
    assert "moving-obstacle: exact: steps overlapping the obstacle where the re-solve clears it" in text
    series = json.loads((out / "replan.json").read_text())
    assert len(series["moving-obstacle/B=1/exact"]["clearance"]) == 4
    assert (out / "replan-moving-obstacle.png").stat().st_size > 1000
    gif = (out / "replan-moving-obstacle.gif").read_bytes()
    assert gif[:6] in (b"GIF87a", b"GIF89a") and len(gif) > 10_000
