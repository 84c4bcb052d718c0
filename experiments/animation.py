"""An animation of a re-planning stream around a moving obstacle (a GIF, matplotlib's animation with
Pillow, which matplotlib already depends on).

Each frame is one step of the stream: the obstacle (a wireframe sphere of its radius), the planned
end-effector path (and the prior's, faint), and the arm at the knot nearest the obstacle, its links
as the segments between the joint origins and its link spheres (the ``SphereObstacles`` term's, at
their radius); the step, the clearance and the update's latency in the title.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

MAX_FRAMES = 60  # frames of a stream longer than this are evenly spaced steps


def _link_spheres(term, robot, q: torch.Tensor) -> tuple:
    """The joint origins and end position ``(d + 1, 3)`` and the link spheres' centres ``(S, 3)`` of
    one configuration ``q (d,)``."""
    origins = robot.joint_positions(q[None])[0]
    points = torch.cat((origins, robot.fk(q[None]).position), 0)
    seg, frac = term.segment, term.fraction.to(points.dtype)
    centres = points[seg] + frac[:, None] * (points[seg + 1] - points[seg])
    return points.numpy(), centres.numpy()


def obstacle_gif(path: Path, problem, stream: torch.Tensor, xis: list, prior: torch.Tensor, seconds, fps: int = 8):
    """Write the GIF of the stream ``stream (S + 1, 1, 6)`` (the obstacle's centre, the via point) with
    the planned trajectories ``xis`` (``S`` of ``(1, T, d)``, after each update), the prior ``(1, T,
    d)`` and each update's seconds ``(S,)``. Returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    robot = problem.robot
    term = problem.terms["obstacle"]
    radius = float(term.radius.detach().reshape(-1)[0])
    link_r = float(term.sphere_radius)
    n = len(xis)
    frames = np.unique(np.linspace(0, n - 1, min(n, MAX_FRAMES)).round().astype(int))
    with torch.no_grad():
        prior_path = robot.fk(prior[0]).position.numpy()
        paths = [robot.fk(xi[0]).position.numpy() for xi in xis]
        clear = [float(problem.clearance(xi, stream[k + 1])) for k, xi in enumerate(xis)]
    everything = np.concatenate([prior_path, *paths, stream[:, 0, :3].numpy()])
    lo, hi = everything.min(0) - 0.15, everything.max(0) + 0.15
    fig = plt.figure(figsize=(6.4, 5.6))
    ax = fig.add_subplot(projection="3d")
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, 14), np.linspace(0, np.pi, 8))
    sphere = np.stack((np.cos(u) * np.sin(v), np.sin(u) * np.sin(v), np.cos(v)))

    def draw(k):
        ax.cla()
        xi = xis[k][0]
        centre = stream[k + 1, 0, :3].numpy()
        with torch.no_grad():
            per_knot = term.surface_distances(xi[None], stream[k + 1], robot).amin(dim=(2, 3))[0]
            near = int(per_knot.argmin())  # the knot whose arm comes nearest
            points, centres = _link_spheres(term, robot, xi[near])
        ax.plot(*prior_path.T, color="tab:blue", lw=0.8, alpha=0.4, label="prior path")
        ax.plot(*paths[k].T, color="tab:red", lw=1.6, label="planned path (Newton re-solve)")
        ax.plot(*points.T, "-o", color="k", lw=2.0, ms=2.5, label=f"arm at knot {near} (nearest the obstacle)")
        ax.scatter(*centres.T, s=90, color="tab:blue", alpha=0.3, depthshade=False,
                   label=f"link spheres (r={100 * link_r:.0f} cm)")
        ax.plot_wireframe(*(centre[:, None, None] + radius * sphere), color="tab:orange", lw=0.6,
                          label="obstacle")
        ax.set(xlim=(lo[0], hi[0]), ylim=(lo[1], hi[1]), zlim=(lo[2], hi[2]), xlabel="x (m)", ylabel="y (m)",
               zlabel="z (m)")
        ax.set_title(f"step {k + 1}/{n}: clearance {1e3 * clear[k]:+.0f} mm, update {1e3 * float(seconds[k]):.2f} ms",
                     fontsize=9)
        ax.legend(fontsize=6, loc="upper left")

    anim = FuncAnimation(fig, draw, frames=frames, interval=1000 // fps)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial.gif")
    try:
        anim.save(tmp, writer=PillowWriter(fps=fps), dpi=80)
        tmp.replace(path)  # whole or not at all
    finally:
        plt.close(fig)
        tmp.unlink(missing_ok=True)
    return path
