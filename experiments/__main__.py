"""``python -m experiments COMMAND``: the reproduction, benchmarks and examples.

Each command lives in its own module and is imported only when it runs.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

# command -> (module, one-line help)
COMMANDS = {
    "demo": ("experiments.demo", "load the Panda, FK on a batch, print positions and timings"),
    "bench-fk": ("experiments.bench_fk", "pytorch-kinematics vs the fast FK path"),
    "bench-hessian": ("experiments.bench_hessian", "dense vs structured Hessian + solve"),
    "bench-solve": ("experiments.bench_solve", "warm re-solves: IPOPT vs Newton vs SciPy SLSQP"),
    "bench-adapt": ("experiments.bench_adapt", "Algorithm 1 latency and throughput vs re-solves"),
    "learn": ("experiments.learn", "train a network through ArgminLayer"),
    "reproduce": ("experiments.reproduce", "the paper's three benchmarks, metrics, table, figures"),
    "dataset-stats": ("experiments.dataset_stats", "how planner-like the saved data sets are"),
}


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(prog="python -m experiments", description=__doc__)
    parser.add_argument("command", choices=sorted(COMMANDS),
                        help="; ".join(f"{k}: {v[1]}" for k, v in COMMANDS.items()))
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0 if argv else 2
    args, rest = parser.parse_known_args(argv[:1])
    # The hot loops here are many small batched ops; on a few cores torch's intra-op threads
    # only contend (measured: a 7x7 batched Cholesky 100x slower with 2 threads while another
    # process runs). One thread unless TORCH_ARGMIN_THREADS says otherwise.
    import torch

    torch.set_num_threads(int(os.environ.get("TORCH_ARGMIN_THREADS", "1")))
    module = importlib.import_module(COMMANDS[args.command][0])
    return int(module.main(argv[1:]) or 0)


if __name__ == "__main__":
    sys.exit(main())
