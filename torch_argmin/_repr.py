"""Compact one-line ``repr`` of the result dataclasses: shapes, status counts, iterations, time
(printing a result must not print every tensor in full)."""
from __future__ import annotations

import torch


def counts(labels: list) -> dict:
    """How many of each label, in the order they first appear."""
    return {s: labels.count(s) for s in dict.fromkeys(labels)}


def shape(t) -> str:
    if not isinstance(t, torch.Tensor):
        return type(t).__name__
    return f"({', '.join(str(n) for n in t.shape)}) {str(t.dtype).replace('torch.', '')}"


def spread(t: torch.Tensor) -> str:
    """``median (min-max)`` of an integer tensor, ``-`` when empty."""
    if not isinstance(t, torch.Tensor) or t.numel() == 0:
        return "-"
    v = t.flatten().cpu()
    return f"{int(v.median())} ({int(v.min())}-{int(v.max())})"


def line(name: str, **fields) -> str:
    return f"{name}(" + ", ".join(f"{k}={v}" for k, v in fields.items()) + ")"
