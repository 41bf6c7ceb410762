"""Two-view triangulation and its covariance: calib_core.vision.triangulate.

No images here: points are projected with the real camera model and Gaussian pixel noise is
added, so the statistics can be checked against their expected values by Monte Carlo.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calib_core.vision.triangulate import correct_matches, projection_jacobian, sampson_distance, triangulate

N_MC = 20000


@pytest.fixture(scope="module")
def cloud(stereo):
    """~N_MC camera-frame points 0.7–1.1 m deep, in both images, and their distorted pixels."""
    rng = np.random.default_rng(1)
    n = N_MC + 500
    X = np.column_stack([100 + rng.uniform(-150, 150, n), rng.uniform(-150, 150, n), rng.uniform(700, 1100, n)])
    left, right = stereo.project(X)
    keep = np.flatnonzero(stereo.in_image(left) & stereo.in_image(right))[:N_MC]
    assert len(keep) == N_MC
    return X[keep], left[keep], right[keep]


def test_exact_projections_are_recovered(stereo, cloud):
    """Noise-free distorted pixels → the points to 1e-6 mm (undistortion converges to 1e-12)."""
    X, left, right = cloud
    tri = triangulate(stereo, left, right)
    assert np.abs(tri.points - X).max() < 1e-6
    assert tri.epipolar_px.max() < 1e-6
    assert tri.covariance.shape == (len(X), 3, 3)
    np.testing.assert_allclose(tri.covariance, np.swapaxes(tri.covariance, 1, 2), atol=1e-15)
    assert (np.linalg.eigvalsh(tri.covariance) > 0).all()


@pytest.fixture(scope="module")
def noisy(stereo, cloud):
    """The cloud triangulated from pixels with σ = 0.3 px Gaussian noise per coordinate."""
    _, left, right = cloud
    sigma = 0.3
    rng = np.random.default_rng(2)
    nl = left + rng.normal(0.0, sigma, left.shape)
    nr = right + rng.normal(0.0, sigma, right.shape)
    return sigma, nl, nr, triangulate(stereo, nl, nr, pixel_sigma=sigma)


def test_covariance_is_calibrated(cloud, noisy):
    """Mean squared Mahalanobis distance of the error = 3 (χ² with 3 dof) for σ = 0.3 px.

    Over N = 20000 points its sampling std is √(6/N) ≈ 0.017; the first-order covariance adds a
    small bias (measured ≈ +0.05 here): |mean − 3| < 0.12 is ~7 sampling σ, while a covariance off
    by 10 % in scale moves the mean by 0.3 (and the 95 % χ² quantile check below by ≥ 2 %).
    """
    X = cloud[0]
    _, _, _, tri = noisy
    e = tri.points - X
    d2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(tri.covariance), e)
    assert abs(d2.mean() - 3.0) < 0.12, d2.mean()
    inside = np.mean(d2 < 7.8147)  # χ²₃ 95 % quantile; binomial std 0.0015
    assert abs(inside - 0.95) < 0.01, inside


def test_depth_to_lateral_ratio(stereo):
    """One point midway between the cameras, at (100, 0, z): std(depth) / std(y) = 2 z / b.

    y (vertical) is lateral in both views and not mixed with depth (the point is at y = 0); for a
    rectified-like rig σ_y = z σ / (f √2) and σ_z = √2 z² σ / (f b), so the ratio is 2z/b (8.5 at
    850 mm, 10 at 1 m). 20000 samples: the ratio's sampling std ≈ 0.7 %; the formula ignores the
    0.5° toe-in and the 0.3 % focal difference: within 4 %. The covariance must say the same (2 %).
    """
    rng = np.random.default_rng(3)
    sigma, n = 0.2, 20000
    for z in (850.0, 1000.0):
        X = np.array([[100.0, 0.0, z]])
        left, right = stereo.project(X)
        nl = left + rng.normal(0, sigma, (n, 2))
        nr = right + rng.normal(0, sigma, (n, 2))
        tri = triangulate(stereo, nl, nr, pixel_sigma=sigma)
        e = tri.points - X
        ratio = e[:, 2].std() / e[:, 1].std()
        assert ratio == pytest.approx(2 * z / stereo.baseline_mm, rel=0.04), (z, ratio)
        C = tri.covariance.mean(axis=0)
        assert np.sqrt(C[2, 2] / C[1, 1]) == pytest.approx(ratio, rel=0.02)
        # and the absolute lateral std: z σ / (f √2)
        assert e[:, 1].std() == pytest.approx(z * sigma / (1800.0 * np.sqrt(2)), rel=0.03)


def test_optimal_triangulation_beats_the_naive_one(stereo, cloud, noisy):
    """correctMatches + triangulatePoints vs triangulatePoints on the raw undistorted pixels.

    Per point, the optimal (Hartley–Sturm) point has the smallest reprojection error of all
    3D points (it is the ML estimate): never larger than the naive one's (1e-9 px² slack for
    rounding). In 3D the two are close for this near-rectified rig, so the RMS error over the
    20000 points may differ only in the 4th digit: optimal ≤ 1.001 × naive.
    """
    X = cloud[0]
    tri = noisy[3]
    P1, P2 = stereo.projection_matrices
    Xh = cv2.triangulatePoints(P1, P2, tri.left_ideal.T, tri.right_ideal.T)
    naive = (Xh[:3] / Xh[3]).T

    def reprojection_cost(points):
        a, b = stereo.project(points, distort=False)
        return np.sum((a - tri.left_ideal) ** 2, axis=1) + np.sum((b - tri.right_ideal) ** 2, axis=1)

    c_opt, c_naive = reprojection_cost(tri.points), reprojection_cost(naive)
    assert (c_opt <= c_naive + 1e-9).all(), np.max(c_opt - c_naive)
    assert c_opt.mean() < c_naive.mean()
    rms_opt = np.sqrt(np.mean(np.sum((tri.points - X) ** 2, axis=1)))
    rms_naive = np.sqrt(np.mean(np.sum((naive - X) ** 2, axis=1)))
    assert rms_opt <= 1.001 * rms_naive, (rms_opt, rms_naive)


def test_correct_matches_is_opencvs_optimal_correction(stereo, noisy):
    """The iterated correction lands on cv2.correctMatches' (Hartley–Sturm) pixels, to 1e-8 px,
    on the noisy cloud (σ 0.3 px) and with 3 px of noise; the pairs then satisfy the epipolar
    constraint to rounding (Sampson distance < 1e-8 px)."""
    F = stereo.fundamental_matrix
    ul, ur = noisy[3].left_ideal, noisy[3].right_ideal
    rng = np.random.default_rng(5)
    for left, right in ((ul, ur), (ul + rng.normal(0, 3.0, ul.shape), ur + rng.normal(0, 3.0, ur.shape))):
        cl, cr = correct_matches(F, left, right)
        ol, orr = cv2.correctMatches(F, left.reshape(1, -1, 2), right.reshape(1, -1, 2))
        assert np.abs(cl - ol.reshape(-1, 2)).max() < 1e-8
        assert np.abs(cr - orr.reshape(-1, 2)).max() < 1e-8
        assert sampson_distance(F, cl, cr).max() < 1e-8


def test_sampson_distance_estimates_the_pixel_noise(noisy):
    """With σ per coordinate, the Sampson distance is σ·N(0, 1) (one constraint, unit normal in
    the 4-D pixel space): RMS = σ to ~1 % (20000 samples). measure uses this to estimate σ."""
    sigma, _, _, tri = noisy
    assert np.sqrt(np.mean(tri.epipolar_px**2)) == pytest.approx(sigma, rel=0.03)


def test_sampson_distance_of_a_point_off_its_epipolar_line():
    """A horizontal rig (F = [e₁]ₓ): the constraint is v_l = v_r; a pair 2 px apart vertically is
    √2 px from the nearest consistent pair (each pixel moves 1 px)."""
    F = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
    d = sampson_distance(F, np.array([[100.0, 50.0]]), np.array([[80.0, 52.0]]))
    assert d[0] == pytest.approx(np.sqrt(2.0), rel=1e-9)


def test_projection_jacobian_matches_finite_differences(stereo, cloud):
    """∂(u_l, v_l, u_r, v_r)/∂X against central differences (h = 1e-3 mm; truncation ~1e-10)."""
    X = cloud[0][:50]
    J = projection_jacobian(stereo, X)
    h = 1e-3
    num = np.empty_like(J)
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        a = np.hstack(stereo.project(X + d, distort=False))
        b = np.hstack(stereo.project(X - d, distort=False))
        num[:, :, k] = (a - b) / (2 * h)
    np.testing.assert_allclose(J, num, rtol=1e-6, atol=1e-8)


def test_covariance_is_the_inverse_fisher_information(stereo, cloud):
    """covariance = σ² (JᵀJ)⁻¹ with J the projection Jacobian, and scales with σ²."""
    X, left, right = cloud
    X, left, right = X[:100], left[:100], right[:100]
    a = triangulate(stereo, left, right, pixel_sigma=0.1)
    b = triangulate(stereo, left, right, pixel_sigma=0.3)
    np.testing.assert_allclose(b.covariance, 9 * a.covariance, rtol=1e-12)
    J = projection_jacobian(stereo, X)
    np.testing.assert_allclose(a.covariance, 0.01 * np.linalg.inv(np.swapaxes(J, 1, 2) @ J), rtol=1e-6)
