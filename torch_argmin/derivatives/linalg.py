"""The public home of the linear-algebra names of :mod:`torch_argmin.derivatives`: the damping
constants (``DAMPING_START``, ``DAMPING_GROWTH``, ``DAMPING_TRIES``, ``LADDER``, ``SAFETY``, public
since the compiled engine reads them: ``engine.constants``), the matrices
and their factor. The code lives in modules with one job each; this module only re-exports:

- :mod:`.damping`: the damping policy (its constants, ``damped_retry``, the rules);
- :mod:`.factor`: :class:`Factor`, the result of a damped factorisation;
- :mod:`.dense_matrix`: :class:`DenseSymmetric`;
- :mod:`.banded`: :class:`BlockBanded` and :func:`dense_band`;
- :mod:`.lapack`: LAPACK through SciPy (band storage, banded Cholesky and LU);
- :mod:`.block_cholesky`: the batched block-tridiagonal Cholesky in torch.
"""
from __future__ import annotations

from .banded import BlockBanded, dense_band
from .damping import (DAMPING_GROWTH, DAMPING_START, DAMPING_TRIES, LADDER, RETRY_ABOVE_START, SAFETY,
                      SCALE_OFFSET)
from .dense_matrix import DenseSymmetric
from .factor import GAVE_UP, Factor

__all__ = ["DAMPING_START", "DAMPING_GROWTH", "DAMPING_TRIES", "LADDER", "SAFETY", "RETRY_ABOVE_START",
           "SCALE_OFFSET", "GAVE_UP", "Factor", "DenseSymmetric", "BlockBanded", "dense_band"]
