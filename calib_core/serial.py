"""The serial arm: space-frame product of exponentials (seed Eq. 3–4, contract §1).

``F_serial(q) = exp(S_1 q_1) ··· exp(S_n q_n) · home`` with screw axes ``S_i = (v_i, w_i)`` in the
serial base frame at the zero configuration: a revolute joint about unit axis ``w`` through point
``r`` has ``S = (−w × r, w)``; a prismatic joint along unit ``a`` has ``S = (a, 0)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike

from . import se3
from .errors import ReachError
from .se3 import Array


@dataclass(frozen=True)
class Joint:
    """One joint of the serial arm, in the serial base frame at the zero configuration."""

    name: str
    type: str  # "revolute" (rad) or "prismatic" (mm)
    axis: Array  # (3,) unit vector
    point: Array  # (3,) mm, a point on the axis (unused for prismatic joints)
    limits: tuple[float, float]  # rad or mm

    @property
    def screw(self) -> Array:
        """Screw axis ``S = (v, w)`` (6,) of this joint in the serial base frame (seed Eq. 3)."""
        if self.type == "prismatic":
            return np.concatenate([self.axis, np.zeros(3)])
        return np.concatenate([-np.cross(self.axis, self.point), self.axis])


@dataclass(frozen=True)
class SerialArm:
    """A serial arm described by its POE screws; ``home`` is the flange pose at q = 0 (4, 4)."""

    name: str
    joints: tuple[Joint, ...]
    home: Array

    @property
    def dof(self) -> int:
        return len(self.joints)

    @cached_property
    def screws(self) -> Array:
        """Screw axes ``(n, 6)`` in the serial base frame, one row per joint (read-only).

        Computed once: the arm is immutable, and rebuilding them (a cross product and two
        concatenations per joint) was a third of a single pose's forward kinematics."""
        S = np.stack([j.screw for j in self.joints])
        S.setflags(write=False)
        return S

    @property
    def limits(self) -> Array:
        """Joint limits ``(n, 2)`` (lower, upper), rad or mm."""
        return np.array([j.limits for j in self.joints], dtype=float)

    def check_limits(self, q: ArrayLike, *, label: str = "q_serial") -> None:
        """Raise :class:`ReachError` naming the first joint of ``q`` ``(..., n)`` outside its limits."""
        q = np.atleast_2d(np.asarray(q, dtype=float))
        lim = self.limits
        bad = (q < lim[:, 0] - 1e-9) | (q > lim[:, 1] + 1e-9)
        if bad.any():
            row, col = np.argwhere(bad)[0]
            j = self.joints[col]
            where = f"{label}[{col}]" if q.shape[0] == 1 else f"pose {row}: {label}[{col}]"
            unit = "mm" if j.type == "prismatic" else "rad"
            raise ReachError(
                f"{where} = {q[row, col]:.6g} {unit} is outside the limits "
                f"[{lim[col, 0]:.6g}, {lim[col, 1]:.6g}] of joint '{j.name}'"
            )

    def forward_kinematics(self, q: ArrayLike) -> Array:
        """``F_serial(q) = T_base_flange`` (seed Eq. 4, contract §1). ``q (..., n) -> (..., 4, 4)``."""
        q = np.asarray(q, dtype=float)
        T = np.broadcast_to(np.eye(4), q.shape[:-1] + (4, 4)).copy()
        for S, qi in zip(self.screws, np.moveaxis(q, -1, 0), strict=True):
            T = T @ se3.exp_se3(S * qi[..., None])
        return T @ self.home

    def joint_points(self, q: ArrayLike) -> Array:
        """Where the arm is, for drawing: the base origin, each joint's axis point moved by the
        joints before it, and the flange origin, ``(n + 2, 3)`` mm in the serial base frame."""
        q = np.asarray(q, dtype=float)
        out = [np.zeros(3)]
        T = np.eye(4)
        for j, S, qi in zip(self.joints, self.screws, q, strict=True):
            out.append(T[:3, :3] @ j.point + T[:3, 3])
            T = T @ se3.exp_se3(S * qi)
        out.append((T @ self.home)[:3, 3])
        return np.array(out)

    def space_jacobian(self, q: ArrayLike) -> Array:
        """Space Jacobian ``(6, n)``: column i is ``Ad(e^{S_1 q_1} ··· e^{S_{i−1} q_{i−1}}) S_i``.

        ``dF F⁻¹ = (J_s dq)^``: the flange's spatial twist in the serial base frame, ``(v, w)``.
        """
        q = np.asarray(q, dtype=float)
        J = np.zeros((6, self.dof))
        T = np.eye(4)
        for i, S in enumerate(self.screws):
            J[:, i] = se3.adjoint(T) @ S
            T = T @ se3.exp_se3(S * q[i])
        return J
