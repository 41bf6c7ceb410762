"""The tracked pointer's core (calib_core.anatomy.pointer): pivot calibration, its guards, the tip's
propagated covariance, and digitising from rendered stereo images of its ChArUco board."""

from __future__ import annotations

import numpy as np
import pytest

from calib_core import se3
from calib_core.anatomy.pointer import (
    default_pointer_tool,
    measure_tip,
    pivot_calibration,
    rotation_spread_deg,
    tip_in_camera,
)
from calib_core.errors import InputError
from calib_core.vision.camera import default_stereo_camera
from calib_core.vision.measure import MeasurementError
from calib_core.vision.render import charuco_texture, render_pair

TIP = np.array([-120.8, 0.35, 1.6])  # pointer frame, mm
PIVOT = np.array([15.0, -20.0, 800.0])  # camera frame, mm


def pivoting(k: int, rng: np.random.Generator, cone_deg: float = 25.0) -> np.ndarray:
    """``k`` exact poses (k, 4, 4) with the tip at PIVOT, the board facing the camera (+z away)."""
    out = np.empty((k, 4, 4))
    for i in range(k):
        phi = 2 * np.pi * i / k
        w = np.deg2rad(cone_deg) * rng.uniform(0.4, 1.0) * np.array([np.cos(phi), np.sin(phi), 0.0])
        R = se3.exp_so3(w + [0.0, 0.0, rng.uniform(-0.2, 0.2)]) @ se3.exp_so3([0.0, 0.0, np.pi / 2])
        out[i] = se3.make_transform(R, PIVOT - R @ TIP)
    return out


def noisy(T: np.ndarray, rng: np.random.Generator, mm: float, rad: float) -> np.ndarray:
    """Poses with left perturbations: σ ``mm`` per translation axis, ``rad`` per rotation axis."""
    eps = np.concatenate([rng.normal(0, mm, (len(T), 3)), rng.normal(0, rad, (len(T), 3))], axis=1)
    return se3.exp_se3(eps) @ T


def test_pivot_calibration_is_exact_without_noise_and_within_its_covariance_with_it():
    rng = np.random.default_rng(3)
    exact = pivot_calibration(pivoting(16, rng))
    assert np.allclose(exact.tip_offset_mm, TIP, atol=1e-9) and np.allclose(exact.pivot_camera_mm, PIVOT, atol=1e-9)
    assert exact.rms_mm < 1e-9 and exact.n_poses == 16 and exact.spread_deg > 5
    # Noise like the front end's (0.05 mm, 0.5 mrad a pose): the errors follow the result's own
    # covariance (mean Mahalanobis² of the tip error ≈ 3) and the residuals the noise.
    m2, rms = [], []
    for _ in range(150):
        r = pivot_calibration(noisy(pivoting(16, rng), rng, 0.05, 5e-4))
        e = r.tip_offset_mm - TIP
        m2.append(e @ np.linalg.solve(r.tip_offset_covariance, e))
        rms.append(r.rms_mm)
    assert 3 * 0.8 < np.mean(m2) < 3 * 1.25, np.mean(m2)
    # Each residual is the pose's error at the tip, v + w × p (a left perturbation turns about the
    # camera's origin, ~800 mm away): √(3 · 0.05² + 2 · (0.5e-3 · 800)²) ≈ 0.57 mm, less the 6 of 48
    # degrees of freedom the fit takes.
    expected = np.sqrt(3 * 0.05**2 + 2 * (5e-4 * np.linalg.norm(PIVOT)) ** 2) * np.sqrt(42 / 48)
    assert 0.8 * expected < np.median(rms) < 1.25 * expected, (np.median(rms), expected)


def test_pivot_guards_refuse_with_one_line():
    rng = np.random.default_rng(4)
    poses = pivoting(8, rng)
    with pytest.raises(InputError, match="3 poses given, at least 4 are needed"):
        pivot_calibration(poses[:3])
    # Rotations about one axis only (the shaft swung in one plane): the offset along it is undetermined.
    about_x = np.array([se3.make_transform(se3.exp_so3([a, 0, 0]), PIVOT - se3.exp_so3([a, 0, 0]) @ TIP)
                        for a in np.linspace(-0.4, 0.4, 8)])  # fmt: skip
    assert rotation_spread_deg(about_x[:, :3, :3]) < 1e-6
    with pytest.raises(InputError, match="span too little angle"):
        pivot_calibration(about_x)
    with pytest.raises(InputError, match="span too little angle"):
        pivot_calibration(pivoting(8, rng, cone_deg=3.0))
    bad = poses.copy()
    bad[2, 0, 0] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        pivot_calibration(bad)
    bad = poses.copy()
    bad[1, :3, :3] *= 1.1
    with pytest.raises(InputError, match="not a rotation"):
        pivot_calibration(bad)
    with pytest.raises(InputError, match=r"shape \(K, 4, 4\)"):
        pivot_calibration(np.zeros((5, 3, 4)))
    with pytest.raises(InputError, match="3 poses given") as exc:  # one line, naming what was given
        pivot_calibration(poses[:3])
    assert "\n" not in str(exc.value)


def test_the_tip_covariance_agrees_with_a_monte_carlo_spread():
    rng = np.random.default_rng(5)
    T = pivoting(1, rng)[0]
    A = rng.normal(size=(6, 6))
    # A pose covariance like the front end's: ~0.05 mm, ~1 mrad, correlated.
    S = np.diag([0.05, 0.05, 0.15, 1e-3, 1e-3, 4e-4]) @ (np.eye(6) + 0.3 * A @ A.T / 6)
    cov = S @ S.T
    offset_cov = np.diag([0.01, 0.02, 0.005])
    est = tip_in_camera(T, TIP, cov, offset_cov)
    assert np.allclose(est.point, PIVOT)
    n = 20000
    eps = rng.multivariate_normal(np.zeros(6), cov, size=n)
    q = TIP + rng.multivariate_normal(np.zeros(3), offset_cov, size=n)
    Tn = se3.exp_se3(eps) @ T
    tips = np.einsum("nij,nj->ni", Tn[:, :3, :3], q) + Tn[:, :3, 3]
    mc = np.cov(tips.T)
    # Every direction's variance within 25 % (the extreme directions: the eigenvectors of both).
    for M in (mc, est.covariance):
        for u in np.linalg.eigh(M)[1].T:
            ratio = (u @ est.covariance @ u) / (u @ mc @ u)
            assert 0.75 < ratio < 1.25, ratio
    assert np.allclose(tip_in_camera(T, TIP).covariance, 0)


@pytest.fixture(scope="module")
def rendered():
    """Stereo pairs of the default pointer at three touches ~800 mm away, 2 frames each."""
    camera, tool = default_stereo_camera(), default_pointer_tool()
    texture = charuco_texture(tool.spec)
    rng = np.random.default_rng(6)
    out = []
    for tip, tilt in (([0.0, 0.0, 800.0], [0.2, 0.1]), ([-50.0, 30.0, 780.0], [-0.3, 0.25]),
                      ([60.0, -40.0, 830.0], [0.1, -0.4])):  # fmt: skip
        R = se3.exp_so3([*tilt, 0.0]) @ se3.exp_so3([0.0, 0.0, np.pi / 2])  # shaft (−x) pointing down (+y)
        T = se3.make_transform(R, np.asarray(tip) - R @ TIP)
        pairs = [render_pair(camera, T, 0, 0, 0.0, rng=rng, texture=texture) for _ in range(2)]
        out.append((np.asarray(tip), pairs))
    return camera, tool, out


def test_digitised_points_from_rendered_images_are_within_a_millimetre(rendered):
    camera, tool, touches = rendered
    for tip, pairs in touches:
        d = measure_tip(camera, pairs, tool.spec, TIP)
        assert d.n_frames == 2 and len(d.poses) == 2 and d.poses[0].n_corners >= 6
        err = np.linalg.norm(d.point - tip)
        assert err < 1.0, (tip, d.point)
        sigma = np.sqrt(np.trace(d.covariance))
        assert 0.02 < sigma < 1.0 and err < 5 * sigma, (err, sigma)
        assert 0 < d.tool_rms_mm < 0.5
    # A frame without the board is skipped; none with it is the front end's reason.
    blank = (np.full_like(pairs[0][0], 60), np.full_like(pairs[0][1], 60))
    assert measure_tip(camera, [blank, pairs[0]], tool.spec, TIP).n_frames == 1
    with pytest.raises(MeasurementError, match="no ChArUco markers"):
        measure_tip(camera, [blank], tool.spec, TIP)
