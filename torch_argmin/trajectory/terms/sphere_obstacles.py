"""``SphereObstacles``: the arm kept clear of spherical obstacles at every knot (a knot term).

**The arm as spheres.** Each link of a registry arm is the segment between two consecutive joint
origins (and the last joint's origin to the end effector): :func:`arm_spheres` covers each segment
by spheres of radius ``link_radius`` whose centres are spread along it no further apart than
``spacing`` (default: the radius), ends included; a zero-length segment (two joints at one point,
as the Panda's first two) gets one sphere. The layout is computed once from the robot's joint
frames (the segments of a serial chain of revolute joints are rigid); the centres then follow
``robot.joint_positions(q)`` exactly. A sphere with its centre at fraction ``f`` of segment
``i`` is at ``o_i + f (o_{i+1} - o_i)``.

**The obstacles.** ``K`` spheres, centres ``(K, 3)`` (a constant, also ``(B, K, 3)``) or ``3 K``
columns of ``p`` (``p=slice(a, a + 3 K)``, centres in order ``x, y, z`` of each): a moving obstacle
is a task parameter. ``radius``: one for all or ``(K,)``.

**The cost**: with the surface distance ``s = |c - o| - r_link - r_obstacle`` of every link sphere
``c`` and obstacle ``o`` at every knot, ``weight sum max(0, margin - s)^2``: zero where everything
is more than ``margin`` apart, a smooth squared hinge inside. Its Hessian in ``xi`` is one
``d x d`` block per knot (a knot term). An obstacle's centre is not something the trajectory
achieves: in Algorithm 1 those columns of ``p`` are a continuation parameter (they move with the
step, ``p_{k+1} = p_k + eta (p_bar - p_k)``; see :func:`torch_argmin.adapt`).

**Compiled**: the link spheres and one row per obstacle (its weight and reach ``link_radius +
radius + margin``) in the kernels' table, the centres in its ``"o"`` target slot;
``torch_argmin.kernels.terms`` computes, for each link sphere within reach of an obstacle, the
hinge's gradient and Hessian in the sphere's centre and joins them through the centre's Jacobian
(``z_j x (c - o_j)`` for the joints before it) and the second-order kinematics.
"""
from __future__ import annotations

import math

import torch

from ... import _checks
from ..parameters import is_parameter, refuse_reshaped
from .base import Term


def arm_spheres(robot, link_radius: float = 0.05, spacing: float | None = None):
    """The arm's link spheres: ``segment (S,)`` int64 (``i``: from joint origin ``i`` to ``i + 1``,
    ``d - 1``: from the last joint to the end effector), ``fraction (S,)`` along it and the radius.
    Computed from the joint origins at the middle of the joint range."""
    spacing = link_radius if spacing is None else spacing
    if not (link_radius > 0 and spacing > 0):
        raise ValueError(f"link_radius, spacing: expected > 0, got {link_radius!r}, {spacing!r}")
    q = (0.5 * (robot.lower + robot.upper)).to(torch.float64)
    q = torch.where(torch.isfinite(q), q, torch.zeros_like(q))
    points = _chain_points(robot, q[None].to(robot.dtype))[0].to(torch.float64)  # (d + 1, 3)
    segment, fraction = [], []
    for i in range(points.shape[0] - 1):
        length = float(torch.linalg.norm(points[i + 1] - points[i]))
        n = max(1, math.ceil(length / spacing)) if length > 1e-9 else 0
        for k in range(n + 1):
            segment.append(i)
            fraction.append(k / n if n else 0.0)
    return torch.tensor(segment, dtype=torch.int64), torch.tensor(fraction, dtype=torch.float64), link_radius


def _chain_points(robot, q: torch.Tensor) -> torch.Tensor:
    """The joint origins and the end effector: ``q (..., d)`` -> ``(..., d + 1, 3)``."""
    origins = robot.joint_positions(q)
    ee = robot.fk(q).position
    return torch.cat((origins, ee[..., None, :]), dim=-2)


class SphereObstacles(Term):
    """``weight sum_{knots, link spheres, obstacles} max(0, margin - surface distance)^2``."""

    role = "knot"
    kind = "sphere_obstacles"
    kernel = True
    kernel_slot = "o"
    kernel_partials = {"weight": "o_rho", "target": "o"}  # (radius and margin: by autograd)
    tensors_named = ("weight", "radius", "margin")
    _assignable = ("weight", "target", "radius", "margin")

    def __init__(self, weight=1e4, radius=0.05, margin=0.03, centers=None, p=None, link_radius: float = 0.05,
                 spacing: float | None = None):
        count = None
        if centers is not None:
            c = torch.as_tensor(centers) if not isinstance(centers, torch.Tensor) else centers
            if c.ndim not in (2, 3) or c.shape[-1] != 3 or c.shape[-2] == 0:
                raise ValueError(f"centers: expected (K, 3) or (B, K, 3) with K >= 1, got shape {tuple(c.shape)}")
            if is_parameter(c):  # (it is stored as (1 | B, 3 K): a reshaped view would not be the optimizer's)
                raise ValueError("centers: an nn.Parameter would be reshaped ((K, 3) -> (1, 3 K)) and so not be "
                                 "the tensor your optimizer holds; give the centres as columns of p (p=slice(a, "
                                 "b)), or as a plain tensor that requires grad")
            count = c.shape[-2]
            centers = c.reshape(*c.shape[:-2], 3 * count)
        elif isinstance(p, slice) and isinstance(p.start, int) and isinstance(p.stop, int):
            if (p.stop - p.start) <= 0 or (p.stop - p.start) % 3:
                raise ValueError(f"p: expected 3 K columns (K obstacle centres), got {p!r}")
            count = (p.stop - p.start) // 3
        self.width = 3 * count if count else 3
        super().__init__(weight, target=centers, p=p)
        self.count = count or 1
        self._shape_given = dict(radius=radius, margin=margin, link_radius=link_radius, spacing=spacing)

    def _attach_more(self, spec):
        given = spec._shape_given
        self.radius = self._checked("radius", given["radius"])
        self.margin = self._checked("margin", given["margin"])
        self.link_radius, self.spacing = float(given["link_radius"]), given["spacing"]

    def _checked(self, name, value):
        if name == "radius":
            r = torch.as_tensor(value, dtype=self.dtype, device=self.device) if not isinstance(value, torch.Tensor) else value
            r = _checks.tensor(f"{self.name}.radius", r, dtype=self.dtype, device=self.device)
            if r.ndim > 1 or (r.ndim == 1 and r.shape[0] != self.count) or bool((r < 0).any()):
                raise ValueError(f"{self.name}.radius: expected a number >= 0 or ({self.count},), got {value!r}")
            return r.reshape(()) if r.numel() == 1 and r.ndim == 0 else r
        if name == "margin":
            m = self._scalar("margin", value, nonnegative=True)
            if not float(m) > 0:
                raise ValueError(f"{self.name}.margin: expected > 0, got {float(m)!r}")
            return m
        return self._scalar(name, value, nonnegative=True)

    def _constant(self, value):
        if is_parameter(value):  # used as it is: only in the shape the term stores
            if value.ndim != 2 or value.shape[-1] != 3 * self.count:
                refuse_reshaped(f"{self.name}.target", value, f"(1, {3 * self.count}) or (B, {3 * self.count})")
            return super()._constant(value)
        if isinstance(value, torch.Tensor) and value.ndim >= 2 and value.shape[-1] == 3 and value.shape[-2] == self.count:
            value = value.reshape(*value.shape[:-2], 3 * self.count)  # (K, 3) or (B, K, 3) as given
        return super()._constant(value)

    def bind(self, robot) -> None:
        """The link spheres of ``robot`` (:func:`arm_spheres`), once at attachment."""
        segment, fraction, radius = arm_spheres(robot, self.link_radius, self.spacing)
        object.__setattr__(self, "segment", segment.to(self.device))
        object.__setattr__(self, "fraction", fraction.to(dtype=self.dtype, device=self.device))
        object.__setattr__(self, "sphere_radius", radius)

    @property
    def kernel_rows(self) -> int:
        return self.count

    def lower(self, rows) -> None:
        radius = self.radius.detach().to("cpu", torch.float64).reshape(-1).expand(self.count)
        reach = [self.sphere_radius + float(r) + float(self.margin.detach()) for r in radius]
        rows.spheres(self.segment.tolist(), self.fraction.tolist(), float(self.weight.detach()), reach)

    def describe(self) -> str:
        where = (f"p[:, {self.columns.start}:{self.columns.stop}]" if self.columns is not None else "constant")
        return (f"SphereObstacles(weight={float(self.weight.detach()):g}, {self.count} obstacle(s) at {where}, "
                f"margin={float(self.margin.detach()):g}, {self.segment.numel()} link spheres)")

    def _key_extra(self) -> tuple:
        return (self.link_radius, self.spacing)

    def centers(self, p: torch.Tensor) -> torch.Tensor:
        """The obstacles' centres at ``p``: ``(B | 1, K, 3)``."""
        t = self.target_at(p)
        return t.reshape(t.shape[0], self.count, 3)

    def link_centers(self, xi: torch.Tensor, robot) -> torch.Tensor:
        """The link spheres' centres at every knot: ``xi (B, T, d)`` -> ``(B, T, S, 3)``."""
        pts = _chain_points(robot, xi)  # (B, T, d + 1, 3)
        a, b = pts[..., self.segment, :], pts[..., self.segment + 1, :]
        return a + self.fraction[:, None] * (b - a)

    def surface_distances(self, xi: torch.Tensor, p: torch.Tensor, robot) -> torch.Tensor:
        """``(B, T, S, K)``: link sphere to obstacle, surface to surface (negative where they overlap)."""
        c = self.link_centers(xi, robot)[..., :, None, :]  # (B, T, S, 1, 3)
        o = self.centers(p)[:, None, None]  # (B | 1, 1, 1, K, 3)
        gap = torch.sqrt((c - o).square().sum(-1) + 1e-18)  # smooth at a coincidence, 1e-9 m
        return gap - self.sphere_radius - self.radius

    def knot_value(self, xi: torch.Tensor, p: torch.Tensor, robot) -> torch.Tensor:
        """``xi (B, T, d)``, ``p (B, m)`` -> ``(B,)``."""
        s = self.surface_distances(xi, p, robot)
        return self.weight * torch.relu(self.margin - s).square().sum((1, 2, 3))

    def clearance(self, xi: torch.Tensor, p: torch.Tensor, robot) -> torch.Tensor:
        """The smallest surface distance over knots, link spheres and obstacles: ``(B,)``."""
        return self.surface_distances(xi, p, robot).amin(dim=(1, 2, 3))

    def symbolic(self, ca, sym):
        centres = self.symbolic_target(sym)
        radius = self.radius.detach().cpu().double().reshape(-1).numpy()
        seg, frac = self.segment.tolist(), self.fraction.tolist()
        out = 0
        for t in range(sym.T):
            pts = sym.chain_points(t)
            for s in range(len(seg)):
                c = pts[seg[s]] + frac[s] * (pts[seg[s] + 1] - pts[seg[s]])
                for k in range(self.count):
                    o = centres[3 * k:3 * k + 3]
                    r = float(radius[k] if radius.size > 1 else radius[0])
                    gap = ca.sqrt(ca.sumsqr(c - o) + 1e-18) - self.sphere_radius - r
                    out = out + ca.fmax(0, float(self.margin.detach()) - gap) ** 2
        return float(self.weight.detach()) * out
