"""The Robot interface: joint limits, batched forward kinematics and Jacobians."""
from __future__ import annotations

import contextlib
import io
from dataclasses import dataclass
from pathlib import Path

import torch

from . import _registry
from ._chain import SerialChainData, cached_chain
from . import _fk
from ._fk import FastKinematics


@dataclass(frozen=True)
class Pose:
    """End-link pose in the root link's frame.

    position: (..., 3) metres; rotation: (..., 3, 3), columns are the end link's axes.
    """

    position: torch.Tensor
    rotation: torch.Tensor


class PoseExpansion:
    """Second-order expansion of the end-link pose at ``q (..., dof)``.

    ``position (..., 3)``, ``rotation (..., 3, 3)``, ``dposition (..., 3, dof)``,
    ``drotation (..., 3, 3, dof)`` and ``dlast_row (..., 3, dof)`` (the derivatives of the
    rotation's last row; both computed on first use); :meth:`contract` gives
    ``sum_k w_k d2 pose_k / dq dq``.
    """

    def __init__(self, kin, lead, pos, rot, dpos, axes):
        self._kin, self._lead = kin, tuple(lead)
        self._rot, self._dpos, self._axes = rot, dpos, axes
        self._drot = self._drotation = self._dlast_row = None
        self.dof = dpos.shape[1]
        self.position = pos.reshape(*lead, 3)
        self.rotation = rot.reshape(*lead, 3, 3)
        self.dposition = dpos.permute(0, 2, 1).reshape(*lead, 3, self.dof)

    def _flat_drotation(self) -> torch.Tensor:
        """``d R / d q_j`` in the kernel's layout ``(N, dof, 3, 3)`` (computed once)."""
        if self._drot is None:
            self._drot = _fk.rotation_derivatives(self._kin, self._rot, self._axes)
        return self._drot

    @property
    def drotation(self) -> torch.Tensor:
        """``d R / d q``: ``(..., 3, 3, dof)``."""
        if self._drotation is None:
            drot = self._flat_drotation()
            self._drotation = drot.permute(0, 2, 3, 1).reshape(*self._lead, 3, 3, self.dof)
        return self._drotation

    @property
    def dlast_row(self) -> torch.Tensor:
        """``d R[2, :] / d q`` (what roll and pitch depend on): ``(..., 3, dof)``."""
        if self._dlast_row is None:
            ju = _fk.last_row_derivatives(self._kin, self._rot, self._axes)
            self._dlast_row = ju.permute(0, 2, 1).reshape(*self._lead, 3, self.dof)
        return self._dlast_row

    def contract(self, weight_position: torch.Tensor, weight_rotation: torch.Tensor | None = None,
                 weight_last_row: torch.Tensor | None = None) -> torch.Tensor:
        """Hessian of ``<weight_position, x(q)> + <weight_rotation, R(q)>`` in ``q``.

        ``weight_position (..., 3)``, ``weight_rotation (..., 3, 3)`` -> ``(..., dof, dof)``; or,
        instead of ``weight_rotation``, ``weight_last_row (..., 3)``: a weight on the rotation's
        last row only (the same as ``weight_rotation`` zero but for that row, computed without
        the rotation's derivatives).
        """
        if (weight_rotation is None) == (weight_last_row is None):
            raise ValueError("contract: expected one of weight_rotation and weight_last_row")
        n = self._dpos.shape[0]
        if weight_last_row is not None:
            h = _fk.contract_second_row(self._kin, self._dpos, self._axes, self._rot,
                                        weight_position.reshape(n, 3), weight_last_row.reshape(n, 3))
        else:
            h = _fk.contract_second(self._kin, self._dpos, self._flat_drotation(), self._axes,
                                    weight_position.reshape(n, 3), weight_rotation.reshape(n, 3, 3))
        return h.reshape(*self._lead, h.shape[-2], h.shape[-1])


class Robot:
    """A serial arm: ``fk(q)``, ``jacobian(q)``, limits, names.

    ``q`` always has shape ``(..., dof)`` with any number of leading dimensions, and the robot's
    dtype and device (see :meth:`to`).
    """

    def __init__(self, name: str, urdf_path: Path, chain: SerialChainData,
                 dtype=torch.float64, device="cpu"):
        self.name = name
        self.urdf_path = Path(urdf_path)
        self._chain = chain
        self.root_link = chain.root_link
        self.ee_link = chain.ee_link
        self.joint_names = [j.name for j in chain.joints]
        self.dof = len(chain.joints)
        self._lower64 = torch.tensor([j.lower for j in chain.joints], dtype=torch.float64)
        self._upper64 = torch.tensor([j.upper for j in chain.joints], dtype=torch.float64)
        try:
            self.lower = self._lower64.to(dtype=dtype, device=device)
        except (RuntimeError, AssertionError, TypeError) as exc:
            raise ValueError(f"device: expected a device torch can use here, got {device!r} ({exc})") from None
        self.upper = self._upper64.to(dtype=dtype, device=device)
        self.device = self.lower.device  # normalised: "cuda" -> "cuda:0"
        self.dtype = dtype
        self._fast = FastKinematics(chain, dtype, self.device)
        self._pk = None

    def __repr__(self) -> str:
        return (f"Robot({self.name!r}, dof={self.dof}, ee_link={self.ee_link!r}, "
                f"dtype={self.dtype}, device={self.device})")

    # -- conversion -------------------------------------------------------------------------
    def to(self, dtype=None, device=None) -> "Robot":
        """A copy of this robot with another dtype and/or device."""
        dtype = self.dtype if dtype is None else dtype
        device = self.device if device is None else device
        _check_dtype(dtype)
        return Robot(self.name, self.urdf_path, self._chain, dtype, device)

    # -- validation -------------------------------------------------------------------------
    def _check_q(self, q) -> torch.Tensor:
        if not isinstance(q, torch.Tensor):
            raise ValueError(f"q: expected a torch.Tensor of shape (..., {self.dof}), got {type(q).__name__}")
        if q.ndim == 0 or q.shape[-1] != self.dof:
            raise ValueError(f"q: expected shape (..., {self.dof}) for {self.name}, got {tuple(q.shape)}")
        if q.dtype != self.dtype:
            raise ValueError(f"q: expected dtype {self.dtype} (the robot's; use robot.to(dtype=...)), "
                             f"got {q.dtype}")
        if q.device != self.device:
            raise ValueError(f"q: expected device {self.device} (the robot's), got {q.device}")
        if not bool(torch.isfinite(q).all()):
            raise ValueError("q: expected finite joint values, got NaN or inf")
        return q

    # -- kinematics -------------------------------------------------------------------------
    def fk(self, q: torch.Tensor, backend: str = "fast") -> Pose:
        """Pose of ``ee_link``: ``q (..., dof)`` -> ``Pose(position (..., 3), rotation (..., 3, 3))``.

        Differentiable to any order. ``backend="fast"`` (default) is the folded kernel built from
        the URDF's float64 origins; ``backend="pk"`` is pytorch-kinematics with exact autograd.
        """
        q = self._check_q(q)
        lead = q.shape[:-1]
        flat = q.reshape(-1, self.dof)
        if backend == "fast":
            pos, rot = self._fast.forward(flat)
        elif backend == "pk":
            m = self.pk_chain.forward_kinematics_tensor(flat, analytical_grad=False)[self._pk_ee]
            pos, rot = m[:, :3, 3], m[:, :3, :3]
        else:
            raise ValueError(f"backend: expected 'fast' or 'pk', got {backend!r}")
        return Pose(pos.reshape(*lead, 3), rot.reshape(*lead, 3, 3))

    def rotation_last_row(self, q: torch.Tensor) -> torch.Tensor:
        """``fk(q).rotation[..., 2, :]`` (what roll and pitch depend on): ``q (..., dof)`` ->
        ``(..., 3)``, a few times cheaper than :meth:`fk`. Differentiable."""
        q = self._check_q(q)
        row = self._fast.last_row(q.reshape(-1, self.dof))
        return row.reshape(*q.shape[:-1], 3)

    def jacobian(self, q: torch.Tensor) -> torch.Tensor:
        """Geometric Jacobian of ``ee_link`` in the root frame: ``q (..., dof)`` -> ``(..., 6, dof)``.

        Rows 0-2: linear velocity, rows 3-5: angular velocity. Differentiable.
        """
        q = self._check_q(q)
        lead = q.shape[:-1]
        lin, ang = _fk.geometric_jacobian(self._fast, q.reshape(-1, self.dof))
        jac = torch.cat((lin, ang), dim=-1).transpose(-1, -2)
        return jac.reshape(*lead, 6, self.dof)

    def joint_positions(self, q: torch.Tensor) -> torch.Tensor:
        """World positions of the movable joints' origins: ``q (..., dof)`` -> ``(..., dof, 3)``."""
        q = self._check_q(q)
        _, _, _, origins = self._fast.forward(q.reshape(-1, self.dof), frames=True)
        return origins.reshape(*q.shape[:-1], self.dof, 3)

    def fk_second_order(self, q: torch.Tensor) -> "PoseExpansion":
        """Pose, its analytic Jacobians, and contracted second derivatives, ``q (..., dof)``.

        What a Newton or sensitivity Hessian needs from kinematics: see :class:`PoseExpansion`.
        Values only (no autograd graph); they agree with autograd through :meth:`fk`.
        """
        q = self._check_q(q)
        with torch.no_grad():
            flat = q.reshape(-1, self.dof).detach()
            pos, rot, dpos, axes = _fk.position_first_order(self._fast, flat)
        return PoseExpansion(self._fast, q.shape[:-1], pos, rot, dpos, axes)

    def folded_chain(self) -> "_fk.FoldedChain":
        """The chain's constants as the fast kernel uses them (float64 numpy arrays), for
        building the same kinematics elsewhere (e.g. symbolically, for a CasADi baseline).

        The end-link pose is ``G_0 G_1 ... G_{dof-1} tail`` with the joint transforms
        ``G_j = [[k_j Rz(q_j), u_j], [0, 1]]`` (revolute) or ``[[k_j, u_j + w_j q_j], [0, 1]]``
        (prismatic), 4x4 homogeneous, in the root link's frame.
        """
        return self._fast.folded()

    # -- pytorch-kinematics reference chain ---------------------------------------------------
    @property
    def pk_chain(self):
        """The pytorch-kinematics serial chain of this robot (built on first use)."""
        if self._pk is None:
            with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
                import pytorch_kinematics as pk

                chain = pk.build_serial_chain_from_urdf(
                    self.urdf_path.read_bytes(), end_link_name=self.ee_link,
                    root_link_name=self.root_link)
            chain = chain.to(dtype=self.dtype, device=self.device)
            names = chain.get_joint_parameter_names()
            if list(names) != self.joint_names:
                raise RuntimeError(f"pytorch-kinematics orders the joints {names}, "
                                   f"yourdfpy {self.joint_names}")
            self._pk = chain
            self._pk_ee = chain.frame_to_idx[self.ee_link]
        return self._pk


def _check_dtype(dtype) -> None:
    if dtype not in (torch.float32, torch.float64):
        raise ValueError(f"dtype: expected torch.float64 (the reference) or torch.float32, got {dtype!r} "
                         "(half precision is too coarse for the solvers' factorisations)")


def load(name: str = "panda", ee_link: str | None = None, dtype=torch.float64,
         device="cpu") -> Robot:
    """Load a robot of example-robot-data by name (see :func:`available`).

    ``ee_link`` defaults to the robot's flange (``panda_link8`` for the Panda); any link below the
    root may be chosen. Joint names and limits are read with yourdfpy in float64, once: the chain
    is cached on disk (see :mod:`robots._chain`), so a later process loads it without the parser.
    """
    spec = _registry.spec(name)
    _check_dtype(dtype)
    path = _registry.urdf_path(name)
    chain = cached_chain(path, spec.root_link, spec.ee_link if ee_link is None else ee_link)
    return Robot(name, path, chain, dtype, device)
