"""One trajectory problem as CasADi symbols, what the terms' CasADi forms are written against (the
IPOPT baseline, :mod:`torch_argmin.ipopt`).

``Symbolic(ca, problem, x, p, constants)``: ``x (T, d)`` and ``p (m, 1)`` symbols, ``constants`` the
constant targets' symbols (name -> column, the NLP's parameters after ``p``); the kinematics from
the robot's folded chain (:meth:`robots.Robot.folded_chain`, the same URDF data as the torch FK),
each knot's computed once.
"""
from __future__ import annotations


def chain_frames(ca, chain, q):
    """The joint origins ``[(3, 1)] * d`` and the end link's position ``(3, 1)`` and rotation
    ``(3, 3)`` of the folded chain at ``q`` (CasADi). Joint ``j``'s origin is where its motion
    applies: the translation of the product up to and including its fixed transform."""
    g, origins = None, []
    for j, rev in enumerate(chain.revolute):
        k = ca.DM(chain.k[j])
        if rev:
            c, s = ca.cos(q[j]), ca.sin(q[j])
            rz = ca.vertcat(ca.horzcat(c, -s, 0), ca.horzcat(s, c, 0), ca.horzcat(0, 0, 1))
            rot, t = ca.mtimes(k, rz), ca.DM(chain.u[j])
            fixed = ca.DM(chain.u[j])
        else:
            rot, t = k, ca.DM(chain.u[j]) + ca.DM(chain.w[j]) * q[j]
            fixed = ca.DM(chain.u[j])
        origins.append(fixed if g is None else g[:3, 3] + ca.mtimes(g[:3, :3], fixed))
        m = ca.vertcat(ca.horzcat(rot, t), ca.DM([[0, 0, 0, 1]]))
        g = m if g is None else ca.mtimes(g, m)
    g = ca.mtimes(g, ca.DM(chain.tail))
    return origins, g[:3, 3], g[:3, :3]


class Symbolic:
    """The symbols of one problem and its kinematics, knot by knot (computed on first use)."""

    def __init__(self, ca, problem, x, p, constants: dict):
        self.ca, self.problem, self.x, self.p, self.T = ca, problem, x, p, problem.T
        self._constants = constants
        self._chain = problem.robot.folded_chain()
        self._frames: dict = {}

    def _at(self, t: int):
        if t not in self._frames:
            self._frames[t] = chain_frames(self.ca, self._chain, self.x[t, :].T)
        return self._frames[t]

    def pose(self, t: int):
        """``(position (3, 1), rotation (3, 3))`` of the end effector at knot ``t``."""
        _, pos, rot = self._at(t)
        return pos, rot

    def chain_points(self, t: int) -> list:
        """The joint origins and the end effector at knot ``t``: ``d + 1`` columns ``(3, 1)``."""
        origins, pos, _ = self._at(t)
        return origins + [pos]

    def constant(self, term):
        """The symbol of ``term``'s constant target (one of the NLP's parameters)."""
        return self._constants[self.problem.symbolic_name(term)]
