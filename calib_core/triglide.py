"""The triglide: a 3-DOF purely translational parallel manipulator (seed Fig. 2, contract §1).

Slider ``i`` sits at ``s_i = origin_i + p_i · direction_i`` on its rail (parallel base frame, mm);
limb ``i`` of length ``L_i`` joins it to the platform point ``b_i`` (platform frame). The platform
only translates, so its origin ``P`` solves ``|P − c_i| = L_i`` with ``c_i = s_i − b_i``: the
intersection of three spheres. Of its two solutions, ``branch`` picks the one on the ``+z`` (or
``−z``) side of the plane through the three centres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from . import se3
from .errors import ReachError
from .se3 import Array


def _cross(a: Array, b: Array) -> Array:
    """``np.cross`` of (..., 3) arrays, spelled out: the same values in half the time for the
    single poses of live tracking (np.cross's axis handling costs more than the arithmetic)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


@dataclass(frozen=True)
class Triglide:
    """Geometry of the triglide; all vectors in the parallel base (rails) or platform frame, mm."""

    rail_origins: Array  # (3, 3)
    rail_directions: Array  # (3, 3) unit rows
    platform_joints: Array  # (3, 3), platform frame
    limb_lengths: Array  # (3,)
    stroke: tuple[float, float]  # mm, bounds of each p_i
    branch: str = "+z"

    @property
    def _branch_sign(self) -> float:
        return 1.0 if self.branch == "+z" else -1.0

    def check_stroke(self, p: ArrayLike, *, label: str = "q_parallel") -> None:
        """Raise :class:`ReachError` naming the first slider value of ``p`` ``(..., 3)`` off the stroke."""
        p = np.atleast_2d(np.asarray(p, dtype=float))
        lo, hi = self.stroke
        bad = (p < lo - 1e-9) | (p > hi + 1e-9)
        if bad.any():
            row, col = np.argwhere(bad)[0]
            where = f"{label}[{col}]" if p.shape[0] == 1 else f"pose {row}: {label}[{col}]"
            raise ReachError(f"{where} = {p[row, col]:.6g} mm is outside the triglide's stroke [{lo:g}, {hi:g}] mm")

    def sphere_centres(self, p: ArrayLike) -> Array:
        """``c_i = origin_i + p_i direction_i − b_i`` for ``p (..., 3) -> (..., 3, 3)``."""
        p = np.asarray(p, dtype=float)
        return self.rail_origins + p[..., :, None] * self.rail_directions - self.platform_joints

    def platform_position(self, p: ArrayLike) -> Array:
        """Platform origin ``P`` (..., 3) in the parallel base frame for slider values ``p`` (..., 3).

        Three-sphere intersection in closed form: subtracting sphere 1 from spheres 2 and 3 leaves
        two planes whose line ``P0 + t n`` (n ⟂ the centres' plane) meets sphere 1 at two ``t``.
        Raises :class:`ReachError` when the limbs cannot close (the spheres do not meet).
        """
        p = np.asarray(p, dtype=float)
        self.check_stroke(p)
        c = self.sphere_centres(p)
        L = self.limb_lengths
        e1, e2 = c[..., 1, :] - c[..., 0, :], c[..., 2, :] - c[..., 0, :]
        n = _cross(e1, e2)
        nn = np.sum(n * n, axis=-1)
        if np.any(nn < 1e-12):
            raise ReachError("the triglide's sphere centres are collinear: the geometry is degenerate")
        # Point of the line nearest c_0: P0 = c_0 + x with x in span(e1, e2),
        # e_k · x = (|e_k|² + L_0² − L_k²) / 2 for k = 1, 2.
        r1 = 0.5 * (np.sum(e1 * e1, -1) + L[0] ** 2 - L[1] ** 2)
        r2 = 0.5 * (np.sum(e2 * e2, -1) + L[0] ** 2 - L[2] ** 2)
        # x = (r1 (e2 × n) + r2 (n × e1)) / |n|², the dual basis of (e1, e2) in their plane.
        x = (r1[..., None] * _cross(e2, n) + r2[..., None] * _cross(n, e1)) / nn[..., None]
        h2 = L[0] ** 2 - np.sum(x * x, axis=-1)
        if np.any(h2 < 0):
            bad = np.atleast_1d(np.asarray(p))
            raise ReachError(
                f"the triglide cannot assemble at q_parallel = {np.round(bad, 4).tolist()} mm: "
                "the limbs are too short to meet"
            )
        n_unit = n / np.sqrt(nn)[..., None]
        n_unit = n_unit * np.where(n_unit[..., 2:3] * self._branch_sign < 0, -1.0, 1.0)
        return c[..., 0, :] + x + np.sqrt(h2)[..., None] * n_unit

    def forward_kinematics(self, p: ArrayLike) -> Array:
        """``F_parallel(p) = T_parallelbase_platform`` (seed Eq. 4), a pure translation to
        :meth:`platform_position`. ``(..., 3) -> (..., 4, 4)``, as :meth:`SerialArm.forward_kinematics`."""
        return se3.translation(self.platform_position(p))

    def inverse_kinematics(self, P: ArrayLike) -> Array:
        """Slider values ``p`` (3,) that put the platform origin at ``P`` (3,), parallel base frame.

        Per rail, ``|P + b_i − origin_i − p_i d_i| = L_i`` is a quadratic in ``p_i``; of its two
        roots we take the one whose limb ``P − c_i`` points to the ``branch`` side, which for the
        shipped geometry is the assembly mode :meth:`platform_position` returns (its other root
        lies far off the stroke). Where both roots are on the stroke, ``p`` is still a valid
        inverse (``FK(p) = P``) but need not be the one a given ``FK`` input had. Raises
        :class:`ReachError` when ``P`` is out of reach or needs a slider off its stroke.
        """
        P = np.asarray(P, dtype=float)
        e = P + self.platform_joints - self.rail_origins  # (3, 3)
        de = np.sum(self.rail_directions * e, axis=-1)
        disc = de**2 - np.sum(e * e, axis=-1) + self.limb_lengths**2
        if np.any(disc < 0):
            i = int(np.argmax(disc < 0))
            raise ReachError(f"platform position {np.round(P, 4).tolist()} mm is out of reach of limb {i}")
        roots = de[:, None] + np.array([-1.0, 1.0]) * np.sqrt(disc)[:, None]  # (3, 2)
        # Limb vector P − c_i for each root: e_i − p d_i; keep the root on the branch side.
        limb_z = e[:, None, 2] - roots * self.rail_directions[:, None, 2]
        choose = np.argmax(limb_z * self._branch_sign, axis=1)
        p = roots[np.arange(3), choose]
        self.check_stroke(p, label="q_parallel needed")
        return p

    def jacobian(self, p: ArrayLike) -> Array:
        """``dP/dp`` (3, 3) at slider values ``p`` (3,), parallel base frame.

        Differentiating ``|P − c_i|² = L_i²`` gives ``l_iᵀ dP = (l_i · d_i) dp_i`` with limb vectors
        ``l_i = P − c_i``, so ``dP/dp = [l_iᵀ]⁻¹ diag(l_i · d_i)``. Raises :class:`ReachError` at a
        singular configuration (coplanar limbs).
        """
        p = np.asarray(p, dtype=float)
        limbs = self.platform_position(p) - self.sphere_centres(p)
        if abs(np.linalg.det(limbs)) < 1e-9 * np.prod(self.limb_lengths):
            raise ReachError(f"the triglide is singular at q_parallel = {p.tolist()} mm")
        return np.linalg.solve(limbs, np.diag(np.sum(limbs * self.rail_directions, axis=-1)))
