"""torch_argmin: differentiate through the solutions of bound-constrained problems."""
from .orientation import roll_pitch_yaw

__all__ = ["roll_pitch_yaw"]
