"""The result of a damped factorisation: :class:`Factor`, what every matrix's ``factor`` returns."""
from __future__ import annotations

from dataclasses import dataclass

import torch

GAVE_UP = float("inf")  # the damping reported where a fixed damping failed (Factor.failed_where)


@dataclass(frozen=True)
class Factor:
    """A factorisation of ``H_FF + damping I`` per problem; ``solve(rhs)`` works on flat ``(B, n)``.

    ``damping (B,)``: 0 where plain Cholesky succeeded; ``damped (B,)`` bool; ``ok (B,)`` False where
    even the largest damping failed (such problems get a zero solution). Frozen: a factor is
    replaced, never changed (:meth:`failed_where`).
    """

    damping: torch.Tensor
    ok: torch.Tensor
    _solve: object

    @property
    def damped(self) -> torch.Tensor:
        return self.damping > 0

    def solve(self, rhs: torch.Tensor) -> torch.Tensor:
        """``rhs (B, n)`` or ``(B, n, k)`` (zero on fixed variables is enforced) -> same shape."""
        if rhs.dim() == 2:
            return self._solve(rhs.unsqueeze(-1)).squeeze(-1)
        return self._solve(rhs)

    def failed_where(self, mask: torch.Tensor) -> "Factor":
        """The same factor with damping :data:`GAVE_UP` (``inf``) where ``mask (B,)``: how a
        problem whose fixed damping failed is reported (the Newton solve then takes its
        Gauss-Newton step)."""
        return Factor(torch.where(mask, torch.full_like(self.damping, GAVE_UP), self.damping), self.ok, self._solve)
