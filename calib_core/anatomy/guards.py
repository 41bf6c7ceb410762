"""Checks of a fiducial configuration before and after a paired registration.

Refused (:class:`InputError`, one line): fewer than 3 fiducials, unequal counts, non-finite
values, coincident or collinear fiducials. Warned (strings in the result): a nearly collinear
set, a configuration with a symmetry under which a relabelled (swapped) pairing fits as well as
the given one, a measured set that fits the model's mirror image better, targets far outside the
fiducials (TRE grows with the squared distance from the principal axes, eq. 46).

Collinearity is judged on the principal spreads ``λ₁ ≥ λ₂ ≥ λ₃`` of the model fiducials (PCA of
their scatter): ``√(λ₂/λ₁)`` is the RMS distance off the best-fit line relative to the RMS spread
along it. Below :data:`COLLINEAR_BELOW` (5 %) the rotation about that line is undetermined in
practice (FLE 0.25 mm, 4 fiducials spread ±50 mm along a line: ~2° about it) and the set is
refused; below :data:`NEARLY_COLLINEAR_BELOW` (15 %) it is a warning.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from ..errors import InputError
from ..registration import umeyama
from ..se3 import Array
from .paired import fre
from .tre import principal_axes

MIN_FIDUCIALS = 3
COLLINEAR_BELOW = 0.05
NEARLY_COLLINEAR_BELOW = 0.15
SYMMETRY_MAX_N = 10
"""Relabellings are searched exhaustively (with distance pruning) up to this many fiducials."""
FAR_TARGET_GROWTH = 4.0
"""A target outside the fiducials' hull whose ⟨TRE²⟩ exceeds FLE²/N by more than this factor
(eq. 46's ``1 + ⅓ Σ d_k²/f_k²``, i.e. RMS TRE twice that at the centroid) is warned about."""


def check_points(points: ArrayLike, where: str, *, minimum: int = MIN_FIDUCIALS) -> Array:
    """A finite (N, 3) float array with N ≥ ``minimum``, or :class:`InputError` naming ``where``."""
    try:
        P = np.asarray(points, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{where}: expected a list of [x, y, z] points (mm)") from None
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"{where}: expected a list of [x, y, z] points (mm), got shape {P.shape}")
    if not np.all(np.isfinite(P)):
        raise InputError(f"{where}: contains a non-finite value (NaN or infinity)")
    if len(P) < minimum:
        raise InputError(f"{where}: {len(P)} points given, at least {minimum} are needed")
    return P


def check_pairs(X: ArrayLike, Y: ArrayLike, *, where_x: str = "model fiducials", where_y: str = "measured fiducials"):
    """Validate paired fiducials: both (N, 3), N ≥ 3, equal N, finite. Returns ``(X, Y)``."""
    X = check_points(X, where_x)
    Y = check_points(Y, where_y)
    if len(X) != len(Y):
        raise InputError(
            f"{len(X)} {where_x} but {len(Y)} {where_y}: "
            "fiducials pair by index, give the same number in the same order"
        )
    return X, Y


def collinearity(X: ArrayLike) -> float:
    """``√(λ₂/λ₁)`` of the points' principal spreads (0 for collinear points, 1 for isotropic)."""
    lam = principal_axes(X).spread
    return float(np.sqrt(max(lam[1], 0.0) / lam[0])) if lam[0] > 0 else 0.0


def check_configuration(X: ArrayLike, where: str = "model fiducials") -> list[str]:
    """Refuse coincident or collinear fiducials (:class:`InputError`); warnings for nearly collinear ones."""
    X = np.asarray(X, dtype=float)
    lam = principal_axes(X).spread
    if lam[0] <= (1e-6 * max(1.0, float(np.abs(X).max()))) ** 2:
        raise InputError(f"{where}: the points coincide; place the fiducials apart (tens of mm)")
    ratio = collinearity(X)
    if ratio < COLLINEAR_BELOW:
        raise InputError(
            f"{where}: the fiducials are (nearly) collinear (off-line spread {100 * ratio:.1f} % of the along-line "
            f"spread, below {100 * COLLINEAR_BELOW:.0f} %): the rotation about their line is undetermined; "
            "add a fiducial away from the line"
        )
    if ratio < NEARLY_COLLINEAR_BELOW:
        return [
            f"{where}: nearly collinear (off-line spread {100 * ratio:.1f} % of the along-line spread): the rotation "
            "about their line is poorly determined, add a fiducial away from the line"
        ]
    return []


def symmetric_relabellings(X: ArrayLike, tol_mm: float, *, limit: int = 1000, budget: int = 200_000) -> list:
    """Permutations π ≠ id of the fiducials ``X`` (N, 3) that keep every pairwise distance within
    ``tol_mm`` (``|X_π(i) − X_π(j)| ≈ |X_i − X_j|``): the relabellings a rigid motion or a
    reflection could realise. Depth-first search with distance pruning, up to
    :data:`SYMMETRY_MAX_N` points (beyond that, ``[]``), at most ``limit`` permutations and
    ``budget`` search nodes (a tolerance as large as the set would admit all N! of them)."""
    X = np.asarray(X, dtype=float)
    n = len(X)
    if n > SYMMETRY_MAX_N:
        return []
    D = np.linalg.norm(X[:, None] - X[None], axis=2)
    found: list[tuple[int, ...]] = []
    perm: list[int] = []
    used = [False] * n
    nodes = 0

    def extend() -> bool:  # False: stop searching
        nonlocal nodes
        i = len(perm)
        if i == n:
            if perm != list(range(n)):
                found.append(tuple(perm))
            return len(found) < limit
        for j in range(n):
            nodes += 1
            if nodes > budget:
                return False
            if used[j] or any(abs(D[j, perm[k]] - D[i, k]) > tol_mm for k in range(i)):
                continue
            perm.append(j)
            used[j] = True
            go_on = extend()
            perm.pop()
            used[j] = False
            if not go_on:
                return False
        return True

    extend()
    return found


def symmetry_warnings(X: ArrayLike, Y: ArrayLike, fle_mm: float) -> list[str]:
    """Warn when a relabelling of the fiducials fits the measured set about as well as the given
    pairing (a second minimum): with a symmetric configuration a swap of two fiducials during
    digitisation cannot be detected from the FRE, and the registration may be turned.

    Candidates come from :func:`symmetric_relabellings` of the model with a tolerance of
    3·FLE (a swap the measurement cannot tell apart); each is fitted (proper rotations only) and
    warned about when its FRE is within 3·FLE/√N of the given pairing's (or below it: then the
    pairing is probably wrong). The configuration's principal spreads are reported with it
    (two nearly equal spreads allow a rotational symmetry about the third axis)."""
    X = np.asarray(X, dtype=float)
    Y = np.asarray(Y, dtype=float)
    n = len(X)
    tol = max(3.0 * fle_mm, 1e-6)
    base = float(fre(umeyama(X, Y), X, Y))
    worst_alt = None
    for perm in symmetric_relabellings(X, tol):
        Xp = X[list(perm)]
        alt = float(fre(umeyama(Xp, Y), Xp, Y))
        if alt <= base + 3.0 * fle_mm / np.sqrt(n) and (worst_alt is None or alt < worst_alt[1]):
            worst_alt = (perm, alt)
    if worst_alt is None:
        return []
    perm, alt = worst_alt
    moved = [i for i, j in enumerate(perm) if i != j]
    lam = np.maximum(principal_axes(X).spread, 0.0)
    degeneracy = float(min(lam[1] / lam[0], lam[2] / lam[1] if lam[1] > 0 else 0.0))
    swapped = ", ".join(f"{i}→{perm[i]}" for i in moved)
    return [
        f"the fiducial configuration is symmetric: relabelling fiducials {swapped} fits with FRE {alt:.2f} mm "
        f"against {base:.2f} mm for the given pairing (principal spreads {np.sqrt(lam).round(1).tolist()} mm, "
        f"closest ratio {degeneracy:.2f}); a swap cannot be detected, check the labels or use an asymmetric layout"
    ]


def hull_status(X: ArrayLike, targets: ArrayLike) -> Array:
    """Whether each target (M, 3) lies inside the convex hull of fiducials ``X`` (N, 3), (M,) bool.

    A 3-D Delaunay triangulation when the fiducials span a volume; for (nearly) planar sets the
    hull is taken in their plane and a target counts as inside only within 10 % of the in-plane
    RMS radius of it."""
    from scipy.spatial import Delaunay, QhullError

    X = np.asarray(X, dtype=float)
    Q = np.atleast_2d(np.asarray(targets, dtype=float))
    pa = principal_axes(X)
    Xp = (X - pa.centroid) @ pa.axes
    Qp = (Q - pa.centroid) @ pa.axes
    try:
        if len(X) >= 4 and pa.spread[2] > (0.05**2) * pa.spread[0]:
            return Delaunay(Xp).find_simplex(Qp) >= 0
        inside = Delaunay(Xp[:, :2]).find_simplex(Qp[:, :2]) >= 0
    except QhullError:
        return np.zeros(len(Q), dtype=bool)
    return inside & (np.abs(Qp[:, 2]) <= 0.1 * np.sqrt(pa.spread[0] + pa.spread[1]))
