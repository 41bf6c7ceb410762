"""Predicted TRE against Monte Carlo: isotropic (Fitzpatrick eq. 46) and anisotropic (weighted fit).

Monte Carlo: 4000 trials. The relative standard error of an RMS estimated from M trials of a
3-D Gaussian error is about √(2/3)/(2√M) ≈ 0.7 %, so the 10 % target of the issue is checked
with a tighter 5 % (first-order prediction error at FLE 0.25 mm over a ~40 mm configuration is
~1e-5 relative)."""

from __future__ import annotations

import numpy as np
import pytest

from calib_core.anatomy.paired import (
    fre,
    register_paired,
    register_weighted,
    transform_points,
    unweighted_pose_covariance,
)
from calib_core.anatomy.register import register
from calib_core.anatomy.tre import (
    fitzpatrick_tre,
    fle_from_fre,
    principal_axes,
    rms_from_covariance,
    target_covariance,
)

from .conftest import targets_array

M = 4000
FLE = 0.25  # 3-D RMS, mm (the realistic pointer)


def _mc_tre(T_est, T_true, targets):
    est = np.einsum("mij,tj->mti", T_est[:, :3, :3], targets) + T_est[:, None, :3, 3]
    true = transform_points(T_true, targets)
    return np.sqrt(np.mean(np.sum((est - true) ** 2, axis=-1), axis=0))


@pytest.fixture(scope="module")
def isotropic(patient):
    rng = np.random.default_rng(11)
    Y = patient.fiducials_camera + rng.normal(scale=FLE / np.sqrt(3), size=(M, *patient.fiducials_camera.shape))
    return Y, register_paired(patient.fiducials_model, Y)


def test_eq46_matches_monte_carlo_near_and_far(patient, isotropic):
    _, T = isotropic
    tg = targets_array(patient)
    predicted = fitzpatrick_tre(patient.fiducials_model, tg, FLE)
    mc = _mc_tre(T, patient.T_camera_model, tg)
    np.testing.assert_allclose(predicted, mc, rtol=0.05)
    assert predicted[-1] > 4 * predicted[0]  # "far" really is far: TRE grows ~ with the distance


def test_eq46_uses_squared_distances_from_the_axes():
    # Fiducials on a cross in the xy-plane: f_x² = mean distance² from the x axis = b²/2 (+0),
    # f_y² = a²/2, f_z² = (a² + b²)/2. A target at (0, 0, h) is at distance h from axes x and y
    # and 0 from z: ⟨TRE²⟩ = FLE²/N (1 + ⅓ (h²/f_x² + h²/f_y²)).
    a, b, h = 40.0, 20.0, 50.0
    X = np.array([[a, 0, 0], [-a, 0, 0], [0, b, 0], [0, -b, 0]])
    fx2, fy2 = b**2 / 2, a**2 / 2
    expected = np.sqrt(FLE**2 / 4 * (1 + (h**2 / fx2 + h**2 / fy2) / 3))
    np.testing.assert_allclose(fitzpatrick_tre(X, [[0, 0, h]], FLE), [expected], rtol=1e-12)
    np.testing.assert_allclose(principal_axes(X).f2, [b**2 / 2, a**2 / 2, (a**2 + b**2) / 2], rtol=1e-12)


def test_eq46_equals_the_covariance_propagation(patient):
    X, T = patient.fiducials_model, patient.T_camera_model
    tg = targets_array(patient)
    C = np.broadcast_to(FLE**2 / 3 * np.eye(3), (len(X), 3, 3))
    via_cov = rms_from_covariance(target_covariance(T, unweighted_pose_covariance(T, X, C), tg))
    np.testing.assert_allclose(via_cov, fitzpatrick_tre(X, tg, FLE), rtol=1e-9)


def test_fle_from_fre_is_unbiased_on_average(patient, isotropic):
    Y, T = isotropic
    f = fre(T, patient.fiducials_model, Y)
    fle2 = np.array([fle_from_fre(v, len(patient.fiducials_model)) for v in f]) ** 2
    # mean of M estimates of FLE²: χ²(3N − 6) scaled, relative SE √(2/12)/√M ≈ 0.6 %; 3 % tolerance.
    assert np.mean(fle2) == pytest.approx(FLE**2, rel=0.03)


@pytest.fixture(scope="module")
def anisotropic(patient):
    rng = np.random.default_rng(12)
    Y0 = patient.fiducials_camera
    C = patient.stereo_covariances(Y0, 0.08, 4.0)  # depth σ 4× lateral, FLE ≈ 0.3 mm
    Y = patient.noisy(Y0, C, rng, size=M)
    weighted = register_weighted(patient.fiducials_model, Y, np.broadcast_to(C, (M, *C.shape)))
    return C, weighted.T, register_paired(patient.fiducials_model, Y)


def test_anisotropic_weighted_beats_unweighted_and_matches_its_prediction(patient, anisotropic):
    C, T_w, T_u = anisotropic
    X, T0 = patient.fiducials_model, patient.T_camera_model
    tg = targets_array(patient)
    mc_w, mc_u = _mc_tre(T_w, T0, tg), _mc_tre(T_u, T0, tg)
    assert np.all(mc_w < mc_u)
    assert mc_w[-1] < 0.75 * mc_u[-1]  # far from the fiducials the weighting matters most
    pred_w = rms_from_covariance(target_covariance(T0, register_weighted(X, transform_points(T0, X), C).covariance, tg))
    pred_u = rms_from_covariance(target_covariance(T0, unweighted_pose_covariance(T0, X, C), tg))
    np.testing.assert_allclose(pred_w, mc_w, rtol=0.05)
    np.testing.assert_allclose(pred_u, mc_u, rtol=0.05)


def test_anisotropic_covariance_matches_monte_carlo_at_the_far_target(patient, anisotropic):
    C, T_w, _ = anisotropic
    X, T0 = patient.fiducials_model, patient.T_camera_model
    far = patient.targets_model["far"]
    errors = transform_points(T_w, far[None])[:, 0] - transform_points(T0, far[None])[0]
    mc_cov = np.cov(errors.T)
    pred = target_covariance(T0, register_weighted(X, transform_points(T0, X), C).covariance, far)[0]
    # Compare along each principal direction of the prediction (variances to ~2.2 % SE at M = 4000).
    w, V = np.linalg.eigh(pred)
    np.testing.assert_allclose(np.diag(V.T @ mc_cov @ V), w, rtol=0.12)


def test_register_reports_the_prediction_it_uses(patient):
    rng = np.random.default_rng(3)
    Y0 = patient.fiducials_camera
    C = patient.stereo_covariances(Y0, 0.08, 4.0)
    reg = register(patient.fiducials_model, patient.noisy(Y0, C, rng), covariances=C, targets=patient.targets_model)
    assert reg.weighted and reg.fle_source == "covariance"
    out = reg.to_json()
    assert set(out["predicted_tre_mm"]) == {"near", "mid", "far"}
    assert out["predicted_tre_mm"]["far"] > out["predicted_tre_mm"]["near"]
    assert any("far outside the fiducials" in w and "target far" in w for w in reg.warnings)
    assert not any("target near" in w for w in reg.warnings)


def test_with_the_stereo_rigs_own_covariances(patient):
    # The front end's covariance formula (σ_px² (JᵀJ)⁻¹) at the fiducials: depth σ ~8× lateral.
    X, Y0, T0 = patient.fiducials_model, patient.fiducials_camera, patient.T_camera_model
    C = patient.camera_covariances(Y0, pixel_sigma=0.1)
    sd = np.sqrt(np.linalg.eigvalsh(C))
    assert np.all(sd[:, 2] > 5 * sd[:, 1])
    rng = np.random.default_rng(13)
    Y = patient.noisy(Y0, C, rng, size=M)
    tg = targets_array(patient)
    mc_w = _mc_tre(register_weighted(X, Y, np.broadcast_to(C, (M, *C.shape))).T, T0, tg)
    mc_u = _mc_tre(register_paired(X, Y), T0, tg)
    pred_w = rms_from_covariance(target_covariance(T0, register_weighted(X, Y0, C).covariance, tg))
    np.testing.assert_allclose(pred_w, mc_w, rtol=0.05)
    assert mc_w[-1] < 0.5 * mc_u[-1]


def _pointer_rotations(n: int, rng: np.random.Generator, tilt_deg: float = 25.0) -> np.ndarray:
    """A pointer's orientation at each of ``n`` touches: one mean orientation, tilted up to ``tilt_deg``."""
    from calib_core import se3

    mean = se3.exp_so3([0.3, -0.2, 0.1])
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.deg2rad(rng.uniform(0, tilt_deg, n))
    return np.array([se3.exp_so3(a * w) @ mean for a, w in zip(angles, axes, strict=True)])


@pytest.mark.parametrize("weighted", [True, False], ids=["weighted", "unweighted"])
def test_an_error_the_fiducials_share_is_predicted_and_does_not_average_out(patient, weighted):
    """One tip-offset error δ for every touch of a pointer (its pivot calibration's): y_i += R_i δ.
    The prediction with ``common_error`` matches Monte Carlo; without it, it is far too small."""
    rng = np.random.default_rng(21)
    X, T0 = patient.fiducials_model, patient.T_camera_model
    Y0 = patient.fiducials_camera
    n, tg = len(X), targets_array(patient)
    # The per-point part: the camera's (anisotropic) for the weighted fit; isotropic for the
    # unweighted one, whose prediction is eq. 46's covariance form (exact only for isotropic noise).
    C = patient.stereo_covariances(Y0, 0.03, 3.0 if weighted else 1.0)
    S_delta = np.diag([0.15, 0.10, 0.12]) ** 2  # the tip offset's covariance, pointer frame (mm²)
    R = _pointer_rotations(n, rng)
    delta = rng.multivariate_normal(np.zeros(3), S_delta, size=M)  # one per trial, shared by its points
    Y = patient.noisy(Y0, C, rng, size=M) + np.einsum("nij,mj->mni", R, delta)
    if weighted:
        T_est = register_weighted(X, Y, np.broadcast_to(C, (M, *C.shape))).T
        fit = dict(covariances=C)
    else:
        T_est = register_paired(X, Y)
        fit = dict(fle_mm=float(np.sqrt(np.mean(np.trace(C, axis1=1, axis2=2)))))
    mc = _mc_tre(T_est, T0, tg)
    targets = dict(zip(patient.targets_model, tg, strict=True))
    with_term = register(X, Y0, targets=targets, common_error=(R, S_delta), **fit)
    without = register(X, Y0, targets=targets, **fit)
    predicted = np.array([with_term.targets[k].rms_mm for k in targets])
    np.testing.assert_allclose(predicted, mc, rtol=0.05)
    assert np.all(np.array([without.targets[k].rms_mm for k in targets]) < 0.6 * mc)  # it does not average out


def test_a_common_error_of_the_wrong_shape_or_not_a_rotation_is_refused(patient):
    from calib_core.errors import InputError

    X, Y = patient.fiducials_model, patient.fiducials_camera
    R = np.broadcast_to(np.eye(3), (len(X), 3, 3))
    for bad, why in [
        ((R[:-1], np.eye(3) * 0.01), "one per fiducial"),
        ((R * 2.0, np.eye(3) * 0.01), "proper rotation"),
        ((R, -np.eye(3)), "positive definite"),
    ]:
        with pytest.raises(InputError, match=why):
            register(X, Y, fle_mm=0.25, common_error=bad)
