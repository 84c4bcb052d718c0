"""``python -m experiments COMMAND``: the reproduction, benchmarks and examples.

Each command lives in its own module and is imported only when it runs. A bad flag ends a
command with a message naming it (exit 2); a file that cannot be used, with a message naming the
file and what to do (exit 1); Ctrl-C with a one-line message (exit 130).
"""
from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
import warnings

# command -> (module, one-line help)
COMMANDS = {
    "demo": ("experiments.demo", "load the Panda, FK on a batch, print positions and timings"),
    "bench-fk": ("experiments.bench_fk", "pytorch-kinematics vs the fast FK path"),
    "bench-hessian": ("experiments.bench_hessian", "dense vs structured Hessian + solve"),
    "bench-solve": ("experiments.bench_solve", "warm re-solves: IPOPT vs Newton vs SciPy SLSQP"),
    "bench-adapt": ("experiments.bench_adapt", "Algorithm 1 latency and throughput vs re-solves"),
    "bench-obstacles": ("experiments.bench_obstacles", "the via point around an obstacle: composed terms vs the preset"),
    "bench-generic": ("experiments.bench_generic", "the generic autograd path on a user's problem: Hessians by torch.func vs vjp"),
    "bench-train": ("experiments.bench_train", "one training step through ArgminLayer: forward re-solve and backward, B = 1, 16, 256"),
    "warm-start": ("experiments.warm_start", "a learned warm start p -> xi: Newton iterations and time saved on held-out tasks"),
    "learn": ("experiments.learn", "train a network through ArgminLayer"),
    "learn-weights": ("experiments.learn_weights", "recover hidden cost weights from demonstrations through ArgminLayer"),
    "reproduce": ("experiments.reproduce", "the paper's three benchmarks, metrics, table, figures"),
    "replan": ("experiments.replan", "re-planning along a moving task: latency and drift of every method vs IPOPT"),
    "sweep": ("experiments.sweep", "a grid of robots x benchmarks x bands x seeds, locally or on Ray"),
    "dataset-stats": ("experiments.dataset_stats", "how planner-like the saved data sets are"),
}


def _threads(prog: str) -> int | None:
    """``TORCH_ARGMIN_THREADS`` (default 1), or None after an error message when it is not an integer >= 1."""
    text = os.environ.get("TORCH_ARGMIN_THREADS", "1")
    if text.strip().isdigit() and int(text) >= 1:
        return int(text)
    print(f"{prog}: error: TORCH_ARGMIN_THREADS: expected an integer >= 1, got {text!r}", file=sys.stderr)
    return None


@contextlib.contextmanager
def _one_line_file_warnings():
    """Within: warnings about files (recomputed caches) print as ``warning: <message>``, one line."""
    from ._files import FileWarning

    default = warnings.formatwarning

    def short(message, category, filename, lineno, line=None):
        if issubclass(category, FileWarning):
            return f"warning: {message}\n"
        return default(message, category, filename, lineno, line)

    warnings.formatwarning = short
    try:
        yield
    finally:
        warnings.formatwarning = default


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(prog="python -m experiments", description=__doc__)
    parser.add_argument("command", choices=sorted(COMMANDS),
                        help="; ".join(f"{k}: {v[1]}" for k, v in COMMANDS.items()))
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0 if argv else 2
    args, rest = parser.parse_known_args(argv[:1])
    prog = f"{parser.prog} {args.command}"
    # The hot loops here are many small batched ops; on a few cores torch's intra-op threads
    # only contend (measured: a 7x7 batched Cholesky 100x slower with 2 threads while another
    # process runs). One thread unless TORCH_ARGMIN_THREADS says otherwise.
    threads = _threads(prog)
    if threads is None:
        return 2
    import torch

    from ._files import FileError

    torch.set_num_threads(threads)
    try:
        with _one_line_file_warnings():
            module = importlib.import_module(COMMANDS[args.command][0])
            return int(module.main(argv[1:]) or 0)
    except FileError as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
