"""``python -m experiments demo``: load the Panda, FK on a batch, print positions and timings."""
from __future__ import annotations

import argparse
import time

import torch

import robots

from . import _cli


def parser() -> argparse.ArgumentParser:
    """The command line of ``python -m experiments demo``."""
    ap = argparse.ArgumentParser(prog="python -m experiments demo", description=__doc__)
    ap.add_argument("--robot", default="panda", choices=robots.available(), help="robot to load (default panda)")
    ap.add_argument("--batch", type=_cli.positive_int, default=9000,
                    help="configurations in the FK batch, >= 1 (default 9000)")
    return ap


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    t0 = time.perf_counter()
    robot = robots.load(args.robot)
    t_load = time.perf_counter() - t0
    print(robot, f"loaded in {t_load * 1e3:.0f} ms; joints {robot.joint_names}")
    torch.manual_seed(0)
    q = robot.lower + (robot.upper - robot.lower) * torch.rand(args.batch, robot.dof, dtype=robot.dtype)
    robot.fk(q[:10])
    t0 = time.perf_counter()
    pose = robot.fk(q)
    t_fk = time.perf_counter() - t0
    print(f"FK of {args.batch} configurations: {t_fk * 1e3:.1f} ms")
    for i in range(min(3, args.batch)):
        print(f"  q={[round(v, 3) for v in q[i].tolist()]} -> x={[round(v, 4) for v in pose.position[i].tolist()]}")
    return 0
