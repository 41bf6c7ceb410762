"""The contract's point files (§9): ``{"points": [[x, y, z], ...], "names": [...]}``, mm.

Measured fiducials may also carry ``"covariances"`` (N×3×3, mm², camera frame; the stereo
camera's per-point covariance) for the weighted registration. Every error is one
:class:`InputError` line naming the file and the key.
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import InputError
from ..formats import read_json
from ..se3 import Array
from .guards import check_points
from .register import check_covariances


def load_points(
    path: str | os.PathLike, *, minimum: int = 1, allow_covariances: bool = False
) -> tuple[Array, list[str] | None, Array | None]:
    """``(points (N, 3), names or None, covariances (N, 3, 3) or None)`` of a point file."""
    obj = read_json(path)
    if not isinstance(obj, dict) or "points" not in obj:
        raise InputError(f'{path}: expected a JSON object {{"points": [[x, y, z], ...]}}')
    points = check_points(obj["points"], f"{path}: points", minimum=minimum)
    names = obj.get("names")
    if names is not None:
        if not isinstance(names, list) or not all(isinstance(s, str) for s in names) or len(names) != len(points):
            raise InputError(f"{path}: names must be a list of {len(points)} strings, one per point")
        if len(set(names)) != len(names):
            raise InputError(f"{path}: names must be distinct")
    cov = None
    if "covariances" in obj:
        if not allow_covariances:
            raise InputError(f"{path}: covariances are only used for the measured fiducials")
        cov = check_covariances(obj["covariances"], len(points), f"{path}: covariances")
    return points, names, cov


def load_targets(path: str | os.PathLike) -> dict[str, Array]:
    """Named targets (model frame) of a point file; unnamed ones are ``target_1``, ``target_2``, …"""
    points, names, _ = load_points(path, minimum=1)
    names = names or [f"target_{i + 1}" for i in range(len(points))]
    return dict(zip(names, np.asarray(points), strict=True))
