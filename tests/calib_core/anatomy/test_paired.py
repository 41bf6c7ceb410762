"""Paired-point registration: exactness, the reflection guard, the weighted fit."""

from __future__ import annotations

import numpy as np

from calib_core import se3
from calib_core.anatomy.paired import (
    mirror_check,
    register_paired,
    register_weighted,
    transform_points,
)
from calib_core.anatomy.register import register


def test_exact_without_noise(patient):
    X, Y = patient.fiducials_model, patient.fiducials_camera
    T = register_paired(X, Y)
    np.testing.assert_allclose(T, patient.T_camera_model, atol=1e-9)  # exact arithmetic up to rounding
    fit = register_weighted(X, Y, patient.stereo_covariances(Y, 0.1, 4.0))
    np.testing.assert_allclose(fit.T, patient.T_camera_model, atol=1e-9)
    reg = register(X, Y, fle_mm=0.25)
    assert reg.fre_mm < 1e-9 and reg.method == "paired" and reg.fle_source == "given"


def test_mirrored_set_is_not_returned_as_a_reflection(patient):
    X = patient.fiducials_model
    Y_mirror = transform_points(patient.T_camera_model, X * [-1.0, 1.0, 1.0])  # left and right swapped
    T = register_paired(X, Y_mirror)
    assert np.linalg.det(T[:3, :3]) > 0.999  # a rotation, never the reflection that fits perfectly
    check = mirror_check(X, Y_mirror)
    assert check.mirrored and check.fre_reflection_mm < 1e-9 < check.fre_rotation_mm
    reg = register(X, Y_mirror, fle_mm=0.25)
    assert np.linalg.det(reg.T_camera_model[:3, :3]) > 0.999
    assert any("mirror image" in w for w in reg.warnings)
    assert not any("mirror image" in w for w in register(X, patient.fiducials_camera, fle_mm=0.25).warnings)


def test_planar_set_fits_rotation_and_reflection_equally_without_a_warning():
    X = np.array([[0.0, 0, 0], [40, 0, 0], [0, 30, 0], [35, 45, 0], [10, 60, 0]])
    T = se3.make_transform(se3.exp_so3([0.3, -0.2, 1.0]), [5.0, 6.0, 700.0])
    check = mirror_check(X, transform_points(T, X))
    assert check.fre_rotation_mm < 1e-9 and not check.mirrored


def test_weighted_fit_batch_matches_single(patient):
    rng = np.random.default_rng(5)
    Y0 = patient.fiducials_camera
    C = patient.stereo_covariances(Y0, 0.1, 4.0)
    Y = patient.noisy(Y0, C, rng, size=3)
    batch = register_weighted(patient.fiducials_model, Y, np.broadcast_to(C, (3, *C.shape)))
    for k in range(3):
        one = register_weighted(patient.fiducials_model, Y[k], C)
        np.testing.assert_allclose(one.T, batch.T[k], atol=1e-9)
