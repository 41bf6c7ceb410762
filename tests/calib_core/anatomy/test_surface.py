"""Surface refinement on the phantom bone: convergence from rough landmarks, against plain ICP.

Trials: 6 surface-point sets of 200 points (anterior distal bone, σ = 0.25/√3 mm per axis), each
seeded 10° and 5 mm off (the issue's landmark errors). "Converged": the mid-shaft target (~80 mm
from the points) within 1 mm of the truth, 6× its predicted RMS error of ~0.16 mm."""

from __future__ import annotations

import numpy as np
import pytest

from calib_core.anatomy.paired import transform_points
from calib_core.anatomy.register import register
from calib_core.anatomy.surface import icp_point_to_point, refine_surface

from .conftest import perturbed, targets_array

SIGMA = 0.25 / np.sqrt(3)
TRIALS = 6


@pytest.fixture(scope="module")
def trials(patient, surface_index):
    rng = np.random.default_rng(21)
    tg = targets_array(patient)
    T0 = patient.T_camera_model
    out = []
    for _ in range(TRIALS):
        S = transform_points(T0, patient.surface_points_model(200, rng))
        S = S + rng.normal(scale=SIGMA, size=S.shape)
        seed = perturbed(T0, S.mean(axis=0), rng, 10.0, 5.0)
        plane = refine_surface(surface_index, S, seed)
        point = icp_point_to_point(surface_index, S, seed)
        err = [np.linalg.norm(transform_points(f.T, tg) - transform_points(T0, tg), axis=1) for f in (plane, point)]
        out.append((plane, point, *err))
    return out


def test_converges_from_5mm_10deg_landmark_errors(trials):
    mid = [e_plane[1] for _, _, e_plane, _ in trials]
    assert max(mid) < 1.0
    for plane, *_ in trials:
        assert plane.rms_mm < 2 * SIGMA * np.sqrt(1) + 0.05  # point-to-surface RMS ~ the normal noise σ
        assert plane.max_mm >= plane.rms_mm and plane.n_points == 200


def test_at_least_as_accurate_as_plain_icp_seeded_the_same(trials):
    e_plane = np.array([t[2] for t in trials])
    e_point = np.array([t[3] for t in trials])
    rms_plane = np.sqrt(np.mean(e_plane**2, axis=0))
    rms_point = np.sqrt(np.mean(e_point**2, axis=0))
    assert np.all(rms_plane <= rms_point * 1.05), (rms_plane, rms_point)


def test_trimming_ignores_points_off_the_bone(patient, surface_index):
    rng = np.random.default_rng(22)
    T0 = patient.T_camera_model
    S = transform_points(T0, patient.surface_points_model(200, rng)) + rng.normal(scale=SIGMA, size=(200, 3))
    S[:20] += rng.normal(scale=4.0, size=(20, 3))  # 10 % slipped off the bone by ~7 mm
    fit = refine_surface(surface_index, S, perturbed(T0, S.mean(axis=0), rng, 5.0, 3.0))
    mid = patient.targets_model["mid"]
    assert np.linalg.norm(transform_points(fit.T, mid[None]) - transform_points(T0, mid[None])) < 1.0
    assert fit.max_mm > 3.0  # the slipped points show in the max, not hidden by the trimming
    assert not fit.inliers[:20].any() or fit.inliers[:20].sum() < 5


def test_register_with_rough_landmarks_and_surface(patient, surface_index):
    rng = np.random.default_rng(23)
    T0 = patient.T_camera_model
    # 3 rough landmarks, each off by ~4 mm: a poor seed the surface has to correct.
    landmarks = patient.fiducials_model[:3]
    rough = transform_points(T0, landmarks) + rng.normal(scale=4.0 / np.sqrt(3), size=(3, 3))
    S = transform_points(T0, patient.surface_points_model(200, rng)) + rng.normal(scale=SIGMA, size=(200, 3))
    reg = register(landmarks, rough, mesh=surface_index, surface_points=S, targets=patient.targets_model)
    assert reg.method == "paired+surface"
    out = reg.to_json()
    assert set(out["surface"]) >= {"rms_mm", "max_mm", "n_points"} and out["surface"]["n_points"] == 200
    for name, p in patient.targets_model.items():
        err = np.linalg.norm(transform_points(reg.T_camera_model, p[None]) - transform_points(T0, p[None]))
        assert err < 1.0, name
        assert 0 < out["predicted_tre_mm"][name] < 1.0


def test_a_surface_that_lets_the_fit_slide_is_warned_about():
    import trimesh

    from calib_core import se3

    # Points on a cylinder's side only: it slides along and turns about its axis.
    cyl = trimesh.creation.cylinder(radius=20.0, height=100.0, sections=128)
    pts, _ = trimesh.sample.sample_surface(cyl, 2000, seed=1)
    pts = pts[np.abs(pts[:, 2]) < 45.0][:150]
    X = np.array([[20.0, 0, 0], [0, 20, 10], [-20, 0, 30], [0, -20, -20]])
    T = se3.make_transform(se3.exp_so3([0.1, 0.2, 0.3]), [0.0, 0.0, 700.0])
    reg = register(X, transform_points(T, X), fle_mm=0.25, mesh=cyl, surface_points=transform_points(T, pts))
    assert reg.surface.covariance is None
    assert any("do not determine the pose" in w for w in reg.warnings)
