"""``python -m experiments bench-train``: one training step through ``ArgminLayer``, timed.

A training step of a pipeline that learns through the layer (the via-point problem (B), the paper's
T = 50, its weights ``rho_o``, ``rho_x``, ``rho_a`` as ``nn.Parameter`` objects, the via point ``p`` the
output of an upstream model): the forward re-solve warm from the previous step's solutions (the
weights moved by 1 %, as an optimizer step moves them), then the backward of a trajectory loss with
respect to ``p`` and the weights. Measured side by side in one run at each batch size, float64, one
thread (medians of ``--repeats`` calls):

- the compiled engine: the forward; the backward with respect to ``p`` alone and with respect to
  ``p`` and the weights, as the layer runs it (one kernel call: the Hessian solve and the partials
  of ``<grad f, u>``), and as it ran before (the compiled Hessian solve, then torch autograd of the
  cost's gradient for the partials), with their ratio;
- the torch engine: the same forward and backward (its partials are autograd's).

The targets of the backward (via point, with respect to ``p``): <= 1.0 ms at B = 1, <= 0.1 ms per
problem at B = 256.
"""
from __future__ import annotations

import argparse
import statistics
import warnings

import torch
from torch import nn

import robots
import torch_argmin as ta
from torch_argmin import implicit

from . import _cli
from ._problems import make_problem
from ._timing import median_time, table

F64 = torch.float64
LEARNED = ("rho_o", "rho_x", "rho_a")


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments bench-train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", default="panda", choices=robots.available(), help="the arm (default: panda)")
    ap.add_argument("--T", type=_cli.int_range(4, 400), default=50, help="way-points (default: the paper's 50)")
    ap.add_argument("--batches", action=_cli.Extend, type=_cli.int_list(1), default=[1, 16, 256],
                    help="batch sizes, a comma list (default 1,16,256)")
    ap.add_argument("--repeats", type=_cli.int_range(1, 1000), default=15, help="timed calls (median; default 15)")
    ap.add_argument("--no-torch", action="store_true", help="leave the torch engine's rows out")
    return ap


class Step:
    """One batch's training step: the layer with the weights as parameters, the warm start (the
    solutions at the weights before the step), the loss's incoming gradient."""

    def __init__(self, robot, T: int, b: int, engine: str):
        problem, p, line = make_problem("via-point", robot, b, seed=1, T=T)
        before = ta.solve(problem, p, line)
        self.weights = {k: nn.Parameter(problem.weights[k].clone() * 1.01) for k in LEARNED}
        ctx = problem.context
        self.layer = ta.ArgminLayer(ta.ViaPoint(robot, ctx["q_start"], ctx["x_goal"], T=T, **self.weights),
                                    engine=engine)
        self.p, self.warm = p, before.xi
        self.v = torch.linspace(-1.0, 1.0, before.xi[0].numel(), dtype=F64).reshape(before.xi[0].shape)

    def forward(self):
        pp = self.p.clone().requires_grad_(True)
        xi, res = self.layer(pp, self.warm, return_info=True)
        return pp, xi, res

    def backward(self, weights: bool, partials: str):
        """A timed backward of the step's graph (kept): ``partials`` "kernels" (the layer's own) or
        "autograd" (the compiled Hessian solve, then autograd of the cost's gradient)."""
        pp, xi, _ = self.forward()
        loss = (xi * self.v).sum()
        inputs = [pp] + (list(self.layer.parameters()) if weights else [])
        if partials == "kernels":
            return lambda: torch.autograd.grad(loss, inputs, retain_graph=True)
        problem, x = self.layer.problem, xi.detach()
        grad_xi = self.v.expand_as(x)
        tensors = list(self.layer.parameters()) if weights else []

        def old():
            u = implicit.vjp(problem, x, self.p, grad_xi, "active", "auto", self.layer.solver_options.get("engine", "auto"))
            return implicit.autograd_partials(problem, x, self.p, u, True, tensors)

        return old


    def agreement(self) -> float:
        """The largest difference between the two backward paths' gradients (``p`` and the weights),
        relative to the largest entry of each."""
        now = self.backward(True, "kernels")()
        before = self.backward(True, "autograd")()
        before = [before[0]] + list(before[1])
        return max(float((a - b).abs().max() / b.abs().max().clamp_min(1e-300)) for a, b in zip(now, before))


def rows_for(robot, T: int, b: int, repeats: int, torch_rows: bool) -> tuple[list, dict]:
    out, measured = [], {}
    for engine in ("compiled", "torch") if torch_rows else ("compiled",):
        step = Step(robot, T, b, engine)
        reps = repeats if (engine == "compiled" or b <= 16) else max(1, repeats // 5)
        forward = median_time(step.forward, reps)
        _, _, res = step.forward()
        iters = statistics.median(res.iterations.tolist())
        conv = float(res.converged.double().mean()) * 100
        back_p = median_time(step.backward(False, "kernels"), reps)
        back_all = median_time(step.backward(True, "kernels"), reps)
        row = [b, engine, f"{1e3 * forward:.2f}", f"{iters:g}", f"{conv:.0f}", f"{1e3 * back_p:.3f}",
               f"{1e3 * back_p / b:.4f}", f"{1e3 * back_all:.3f}"]
        if engine == "compiled":
            old_p = median_time(step.backward(False, "autograd"), reps)
            old_all = median_time(step.backward(True, "autograd"), reps)
            row += [f"{1e3 * old_p:.3f}", f"{old_p / back_p:.1f}x", f"{1e3 * old_all:.3f}"]
            measured[b] = back_p
            measured[("agree", b)] = step.agreement()
        else:
            row += ["-", "-", "-"]
        total = forward + back_all
        row += [f"{1e3 * total:.2f}", f"{b / total:,.0f}"]
        out.append(row)
    return out, measured


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    torch.set_num_threads(1)
    robot = robots.load(args.robot)
    rows, measured = [], {}
    for b in args.batches:
        with warnings.catch_warnings():  # (the batches' unconverged rows: the table's converged % says so)
            warnings.filterwarnings("ignore", message=r".*(did not converge|is not positive definite)", category=RuntimeWarning)
            r, m = rows_for(robot, args.T, b, args.repeats, not args.no_torch)
        rows += r
        measured.update(m)
    head = ["B", "engine", "forward ms", "Newton iters (median)", "converged %", "backward p ms",
            "backward p ms/problem", "backward p+weights ms", "before: backward p ms (autograd partials)",
            "before / now", "before: backward p+weights ms", "step ms (forward + backward p+weights)",
            "problems/s"]
    print(f"One training step through ArgminLayer: via point ({args.robot}, T={args.T}), weights {list(LEARNED)} "
          f"as nn.Parameters moved 1 % from the warm start's, float64, one thread (medians of {args.repeats} calls; "
          f"the torch engine's at B > 16 of {max(1, args.repeats // 5)})")
    print(table(head, rows))
    agree = max(v for k, v in measured.items() if isinstance(k, tuple))
    print(f"\nthe two backward paths' gradients (p and the weights) agree to {agree:.1e} (largest relative difference)")
    if 1 in measured:
        print(f"backward with respect to p at B=1 (compiled engine): {1e3 * measured[1]:.3f} ms (target <= 1.0 ms)")
    if 256 in measured:
        print(f"backward with respect to p at B=256: {1e3 * measured[256] / 256:.4f} ms per problem (target <= 0.1 ms)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
