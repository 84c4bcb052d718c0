"""Euler angles of rotation matrices in the paper's convention."""
from __future__ import annotations

import torch


def roll_pitch(row: torch.Tensor):
    """Roll and pitch from a rotation's last row ``(R31, R32, R33)``: ``(..., 3)`` -> two ``(...)``
    (what :func:`roll_pitch_yaw` computes for them; they depend on nothing else)."""
    r31, r32, r33 = row.unbind(-1)
    c2 = r32 * r32 + r33 * r33
    ok = c2 > 0
    cos_pitch = torch.where(ok, torch.sqrt(torch.where(ok, c2, torch.ones_like(c2))), torch.zeros_like(c2))
    pitch = -torch.atan2(r31, cos_pitch)
    roll = torch.where(ok, torch.atan2(torch.where(ok, r32, torch.zeros_like(r32)),
                                       torch.where(ok, r33, torch.ones_like(r33))), torch.zeros_like(r32))
    nan = torch.isnan(row).any(-1)  # NaN in, NaN out (the guards above would hide it)
    return torch.where(nan, torch.nan, roll), torch.where(nan, torch.nan, pitch)


def roll_pitch_yaw(rotation: torch.Tensor) -> torch.Tensor:
    """``rotation (..., 3, 3)`` -> ``(..., 3)`` angles (roll, pitch, yaw) in radians.

    roll = atan2(R32, R33), pitch = -asin(R31), yaw = atan2(R21, R11) (1-based indices), the
    convention of the paper. Pitch is computed as ``-atan2(R31, sqrt(R32^2 + R33^2))`` (the same
    value for a rotation matrix), so neither the value nor the gradient is NaN near |R31| = 1; at
    the exact singularity roll and yaw are set to 0 with a zero gradient. A matrix with a NaN
    gives NaN angles.
    """
    if not isinstance(rotation, torch.Tensor) or rotation.ndim < 2 or rotation.shape[-2:] != (3, 3):
        shape = tuple(rotation.shape) if isinstance(rotation, torch.Tensor) else type(rotation).__name__
        raise ValueError(f"rotation: expected a tensor of shape (..., 3, 3), got {shape}")
    if not rotation.is_floating_point():
        raise ValueError(f"rotation: expected a floating-point tensor, got {rotation.dtype}")
    r11, r21 = rotation[..., 0, 0], rotation[..., 1, 0]
    roll, pitch = roll_pitch(rotation[..., 2, :])
    y2 = r11 * r11 + r21 * r21
    oky = y2 > 0
    yaw = torch.where(oky, torch.atan2(torch.where(oky, r21, torch.zeros_like(r21)),
                                       torch.where(oky, r11, torch.ones_like(r11))), torch.zeros_like(r21))
    out = torch.stack((roll, pitch, yaw), dim=-1)
    return torch.where(torch.isnan(rotation).flatten(-2).any(-1, keepdim=True), torch.nan, out)
