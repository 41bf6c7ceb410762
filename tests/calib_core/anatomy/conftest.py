"""A simulated patient shared by the anatomy tests (a coarse bone mesh: the tests need its shape,
not its 50 000 triangles; the benchmark times those)."""

from __future__ import annotations

import numpy as np
import pytest

from calib_core import se3
from calib_core.anatomy.mesh import SurfaceIndex
from calib_core.anatomy.phantom import Patient, bone_mesh


@pytest.fixture(scope="session")
def patient() -> Patient:
    return Patient(mesh=bone_mesh(max_edge_mm=4.0), seed=0)


@pytest.fixture(scope="session")
def surface_index(patient) -> SurfaceIndex:
    return SurfaceIndex(patient.mesh)


def targets_array(patient: Patient) -> np.ndarray:
    return np.array(list(patient.targets_model.values()))


def perturbed(T: np.ndarray, centre: np.ndarray, rng: np.random.Generator, deg: float, mm: float) -> np.ndarray:
    """``T`` turned by ``deg`` about a random axis through ``centre`` and shifted by ``mm`` (camera frame)."""
    a, b = rng.normal(size=3), rng.normal(size=3)
    R = se3.exp_so3(np.deg2rad(deg) * a / np.linalg.norm(a))
    return se3.make_transform(R, centre - R @ centre + mm * b / np.linalg.norm(b)) @ T
