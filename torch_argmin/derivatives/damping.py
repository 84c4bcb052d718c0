"""The damping policy: how much ``lambda`` a factorisation of ``H_FF + lambda I`` gets.

Two levels decide it. This module holds the first, the retry of one factorisation
(:func:`damped_retry`, used by ``DenseSymmetric.factor`` and both routes of
``BlockBanded.factor``); the Newton solve holds the second, the damping each step starts from
(``torch_argmin._newton._next_damping``), summarised below so that the whole policy is read in
one place. The compiled engine mirrors both (``torch_argmin.kernels.linalg.factor`` and its Newton
loop): the ladder's levels, ``DAMPING_START``, ``DAMPING_GROWTH``, ``DAMPING_TRIES``,
``SAFETY``, ``RETRY_ABOVE_START`` and ``SCALE_OFFSET`` are passed to it from here by name
(``engine.constants``: the fields of ``kernels.layout.LadderConstants``).

Rules of one factorisation, per problem of the batch (``damped_retry``):

1. *Scale.* ``scale = SCALE_OFFSET + max |diag A|``, ``A`` the free-restricted matrix (fixed
   variables get an identity row and column). Floors are relative to it.
2. *Fixed damping.* With ``damping=`` given, only that damping is tried; where it fails the
   factor says ``ok`` False and nothing is retried. (The Newton solve's Gauss-Newton steps use
   this: a new factor marks those problems with damping ``inf``, ``Factor.failed_where``.)
3. *First attempt.* Undamped, or at ``start`` where given. Where it succeeds that is the damping
   (0 where plain Cholesky succeeded: nothing is damped silently).
4. *Least retry.* Every later damping is at least ``RETRY_ABOVE_START x start`` (a retry must
   differ from the start that failed) and at least the floor ``DAMPING_START x scale``.
5. *Ladder.* Where a safe damping is known (``SAFETY x`` minus the least eigenvalue, 0 if none
   is negative: of the whole matrix for a dense one; of the way-point blocks for a banded one,
   their non-finite entries read as 0, since ``kron(Q, I_d)`` is positive semi-definite), it is
   computed only for the problems that failed, and ``max(safe x level, floor, least)`` is tried
   for each level of ``LADDER``; the least level that works is kept (over-damping slows Newton
   down). Batched: all levels in one attempt (where none works, the top level's failed attempt
   is what is kept). ``sequential`` (LAPACK, which factors problem by problem anyway): level by
   level from the least, each only where the lower ones failed; the same damping, fewer
   factorisations.
6. *Growth.* What still fails tries ``base x DAMPING_GROWTH^k``, ``base = max(safe, floor,
   least)`` (``safe`` 0 where none was computed), for ``DAMPING_TRIES`` values of ``k``: from 1
   where a safe damping is known (the ladder's top level, ``safe x 1``, already failed), from 0
   where none is. The first that works is kept.
7. *Failure.* Where every try failed: ``ok`` False, the damping stays at its first attempt's (0
   or ``start``), and the factor's solution is zero there.
8. *Reported.* The factor carries the damping per problem (``Factor.damping``, ``damped``); a
   factor is never changed afterwards (``Factor`` is frozen: a changed report is a new factor).

Rules of the Newton solve across its steps (``_newton.box_qp`` and ``_newton._next_damping``;
the numbers are named in ``_newton.py``, which both engines read):

- Each active-set round of a step's box QP factors with ``start`` = the step's least damping
  ``lam``; the step's damping is the largest its rounds used.
- Next step's least damping from the used damping ``lam``, with ``ratio`` the actual over the
  predicted decrease and ``s = 1 + median |diag H|`` (the curvature):

  - a full step with ``ratio > 0.75``: ``lam / 3`` (relaxed, as IPOPT's inertia correction);
  - a full step with ``0.25 < ratio <= 0.75``: ``lam / 2`` (the *halving* branch: a fair
    prediction neither relaxes nor raises the damping much);
  - an accepted step the line search shortened: 0 if it was undamped (it stays undamped),
    else ``min(max(4 lam, 1e-8 s), 1e3 s)``;
  - any other step (a full step with ``ratio <= 0.25``, a rejected one):
    ``min(max(4 lam, 1e-5 s), 1e3 s)``;
  - then a damping below ``1e-8 s`` becomes 0.
- A rejected step is retried at ``max(100 lam, 1e-3 s)`` unless it was negligible (its
  infinity norm at most ``1e-12 (1 + max |x|)``) or ``lam >= MAX_DAMPING x s``
  (``_newton.MAX_DAMPING``); then that problem stops.
- Gauss-Newton (problems whose joint terms alone are strongly convex): the exact ``H_FF`` is
  tried at ``lam`` alone (rule 2); where that fails, the Gauss-Newton model's step, with the
  ladder.
"""
from __future__ import annotations

import torch

DAMPING_START = 1e-10  # the floor of any retried damping, relative to the scale 1 + max |diag|
DAMPING_GROWTH = 100.0  # factor between successive tries after the ladder
DAMPING_TRIES = 8  # tries of growing damping after the ladder
SAFETY = 1.1  # safe damping = 1.1 x (minus the least eigenvalue): positive definite with margin
LADDER = (1e-3, 1e-1, 1.0)  # fractions of the safe damping tried at once, least first
RETRY_ABOVE_START = 10.0  # a retry after a failed ``start`` damps at least 10x that start
SCALE_OFFSET = 1.0  # the scale of a matrix is SCALE_OFFSET + max |diag| (never below 1)


def matrix_scale(max_abs_diag: torch.Tensor) -> torch.Tensor:
    """The scale ``(B,)`` that floors are relative to, from ``max |diag| (B,)`` (rule 1)."""
    return SCALE_OFFSET + max_abs_diag


def _select(payload, rows):
    """Rows of an attempt's payload: a tensor or a tuple of tensors with the batch first."""
    return tuple(p[rows] for p in payload) if isinstance(payload, tuple) else payload[rows]


def damped_retry(diag_scale: torch.Tensor, attempt, first=None,
                  fixed: torch.Tensor | None = None, start: torch.Tensor | None = None,
                  sequential: bool = False):
    """Run ``attempt(index, damping) -> (payload, ok)`` on the problems ``index``.

    First undamped; where that fails and a safe damping ``first`` is known (a ``(B,)`` tensor, or
    a function of the failed indices, so that it is computed only when needed), the ladder
    ``first * LADDER`` is tried in one batched attempt and the least damping that works is kept
    (over-damping slows Newton down); what still fails gets geometrically growing damping.
    ``sequential``: for an ``attempt`` that factors problem by problem anyway (LAPACK), the ladder
    is tried level by level from the least, each level only where the lower ones failed: the
    same damping is kept, with fewer factorisations.
    With ``fixed (B,)`` only that damping is tried; with ``start (B,)`` the first attempt uses
    that damping instead of none, and later ones at least ``RETRY_ABOVE_START`` times it.
    ``diag_scale (B,)``: :func:`matrix_scale` of the matrices. The rules are the module's.
    Returns the damping per problem ``(B,)``, ok ``(B,)``, and (index, payload, ok) pieces."""
    b = diag_scale.shape[0]
    dev = diag_scale.device
    if fixed is not None:  # rule 2
        idx = torch.arange(b, device=dev)
        payload, ok = attempt(idx, fixed.to(diag_scale))
        return fixed.to(diag_scale), ok, [(idx, payload, ok)]
    # rule 3: the first attempt
    damping = torch.zeros(b, dtype=diag_scale.dtype, device=dev) if start is None else start.to(diag_scale).clone()
    todo = torch.arange(b, device=dev)
    payload, ok = attempt(todo, damping)
    least = RETRY_ABOVE_START * damping  # rule 4: what a retry must exceed
    pieces = [(todo, payload, ok)]
    todo = todo[~ok]
    safe = torch.zeros_like(diag_scale)  # the safe damping, computed only where it is needed
    if todo.numel() and first is not None:  # rule 5: the ladder
        safe[todo] = first(todo) if callable(first) else first[todo]
        levels = torch.tensor(LADDER, dtype=diag_scale.dtype, device=dev)
        floor = DAMPING_START * diag_scale[todo]
        lam = torch.maximum(safe[todo][None, :] * levels[:, None], torch.maximum(floor, least[todo])[None, :])
        if sequential:  # the levels are non-decreasing: the first that works is the least
            rest = torch.arange(todo.numel(), device=dev)
            for level in range(len(LADDER)):
                if rest.numel() == 0:
                    break
                payload, ok = attempt(todo[rest], lam[level, rest])
                pieces.append((todo[rest], payload, ok))
                damping[todo[rest[ok]]] = lam[level, rest[ok]]
                rest = rest[~ok]
            todo = todo[rest]
        else:  # one batched attempt of every level
            payload_l, ok_l = attempt(todo.repeat(len(LADDER)), lam.reshape(-1))
            ok_l = ok_l.reshape(len(LADDER), -1)
            pick = torch.where(ok_l.any(0), ok_l.float().argmax(0), torch.full_like(todo, len(LADDER) - 1))
            lam_pick = lam.gather(0, pick[None]).squeeze(0)
            cols = torch.arange(todo.numel(), device=dev)
            ok = ok_l[pick, cols]
            pieces.append((todo, _select(payload_l, pick * todo.numel() + cols), ok))
            damping[todo] = torch.where(ok, lam_pick, damping[todo])
            todo = todo[~ok]
    # rule 6: geometric growth from the largest of the safe damping, the floor and the least retry
    base = torch.maximum(torch.maximum(safe, DAMPING_START * diag_scale), least)
    for i in range(DAMPING_TRIES):
        if todo.numel() == 0:
            break
        lam = base[todo] * (DAMPING_GROWTH ** (i + 1 if first is not None else i))
        payload, ok = attempt(todo, lam)
        pieces.append((todo, payload, ok))
        damping[todo] = torch.where(ok, lam, damping[todo])
        todo = todo[~ok]
    ok_all = torch.ones(b, dtype=torch.bool, device=dev)  # rule 7: what failed every try
    ok_all[todo] = False
    return damping, ok_all, pieces
