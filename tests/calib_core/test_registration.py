"""Pose from points: Umeyama/Kabsch and rigid CPD of calib_core.registration."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calib_core import se3
from calib_core.errors import InputError
from calib_core.registration import rigid_cpd, umeyama
from calib_core.robot import pattern_grid

BOARD = pattern_grid(6, 9, 10.0)  # (54, 3), z = 0, centred


def _transform(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _apply(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    return X @ T[:3, :3].T + T[:3, 3]


def _pose_error(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """(rotation error rad, translation error mm) of T against T_true."""
    dR = T[:3, :3] @ T_true[:3, :3].T
    angle = np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))
    return float(angle), float(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))


def _camera_pose(rng: np.random.Generator) -> np.ndarray:
    """A board pose in front of a camera: random orientation, ~0.5–1 m away."""
    R = Rotation.random(random_state=rng).as_matrix()
    t = rng.uniform([-100, -100, 500], [100, 100, 1000])
    return _transform(R, t)


def _anisotropic_noise(rng, Y, lateral=0.1, depth=0.3):
    """Stereo-like noise: σ_depth along the camera ray through each point, σ_lateral across."""
    u = Y / np.linalg.norm(Y, axis=1, keepdims=True)
    n = rng.normal(size=Y.shape)
    along = np.sum(n * u, axis=1, keepdims=True) * u
    return Y + depth * along + lateral * (n - along)


def _perturb(T: np.ndarray, rng, angle=5 * np.pi / 180, shift=5.0) -> np.ndarray:
    """T composed with a rotation of exactly `angle` and a translation of length `shift`."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    d = rng.normal(size=3)
    d *= shift / np.linalg.norm(d)
    return _transform(Rotation.from_rotvec(angle * axis).as_matrix(), d) @ T


# ------------------------------------------------------------------------------ umeyama
def _random_cloud(rng, n=30):
    return rng.uniform(-100, 100, size=(n, 3))


@pytest.mark.parametrize("angle", [0.0, 1e-6, 0.5, 2.0, np.pi - 1e-3, np.pi - 1e-7, np.pi])
def test_umeyama_exact_on_noise_free_data(angle):
    rng = np.random.default_rng(int(angle * 1000) + 40)
    for X in (_random_cloud(rng), BOARD):
        axis = rng.normal(size=3)
        T_true = _transform(
            Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix(),
            rng.uniform(-1000, 1000, 3),
        )
        T = umeyama(X, _apply(T_true, X))
        # Noise-free, well spread points (≥ 100 mm): the SVD is exact to rounding, ~1e-13 relative;
        # translations up to ~1.7e3 mm → 1e-9 absolute is a comfortable bound on every entry.
        np.testing.assert_allclose(T, T_true, rtol=0, atol=1e-9)


def test_umeyama_batched_equals_per_pose_calls():
    rng = np.random.default_rng(41)
    X = _random_cloud(rng, 20)
    Ts = np.stack([_camera_pose(rng) for _ in range(7)])
    Y = np.einsum("pij,nj->pni", Ts[:, :3, :3], X) + Ts[:, None, :3, 3]
    Y = Y + 0.2 * rng.normal(size=Y.shape)  # noisy, so the answer is not simply Ts
    weights = rng.uniform(0.5, 2.0, size=(7, 20))
    batch = umeyama(X, Y)
    batch_w = umeyama(X, Y, weights)
    assert batch.shape == batch_w.shape == (7, 4, 4)
    for k in range(7):
        # Same arithmetic in a different loop order: last-bit differences on ≤ 1e3 mm entries.
        np.testing.assert_allclose(batch[k], umeyama(X, Y[k]), rtol=0, atol=1e-10)
        np.testing.assert_allclose(batch_w[k], umeyama(X, Y[k], weights[k]), rtol=0, atol=1e-10)


def test_umeyama_weights_matter():
    """Weights down-weight a corrupted point: it must pull the weighted fit far less."""
    rng = np.random.default_rng(42)
    X = _random_cloud(rng, 20)
    T_true = _camera_pose(rng)
    Y = _apply(T_true, X)
    Y[3] += [30.0, -20.0, 10.0]
    w = np.ones(20)
    w[3] = 1e-12
    err_w = _pose_error(umeyama(X, Y, w), T_true)
    err_u = _pose_error(umeyama(X, Y), T_true)
    # With the bad point's weight ~0 the fit is exact (to ~1e-9 relative of its residual share).
    assert err_w[0] < 1e-9 and err_w[1] < 1e-7
    assert err_u[1] > 0.1


@pytest.mark.parametrize("planar", [True, False])
def test_umeyama_never_returns_a_reflection(planar):
    rng = np.random.default_rng(43)
    X = BOARD if planar else _random_cloud(rng)
    mirror = np.diag([1.0, 1.0, -1.0])
    for _ in range(20):
        T_true = _camera_pose(rng)
        Y = _apply(T_true, X)
        for target in (Y, Y @ mirror, -Y):  # proper data and two mirror images of it
            R = umeyama(X, target)[:3, :3]
            # Orthonormal to rounding; det must be +1, not −1.
            np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
            assert abs(np.linalg.det(R) - 1.0) < 1e-12
        if planar:
            # A planar board's mirror image (across its own plane) is reproduced by a rotation,
            # and the exact pose is still recovered from the proper data.
            np.testing.assert_allclose(umeyama(X, Y), T_true, rtol=0, atol=1e-9)


# ------------------------------------------------------------------------------ rigid CPD
def test_cpd_ordered_noisy_equals_umeyama():
    rng = np.random.default_rng(50)
    for _ in range(5):
        T_true = _camera_pose(rng)
        Y = _anisotropic_noise(rng, _apply(T_true, BOARD))
        res = rigid_cpd(BOARD, Y, initial=_perturb(T_true, rng))
        T_u = umeyama(BOARD, Y)
        np.testing.assert_array_equal(res.correspondence, np.arange(len(BOARD)))
        # CPD ends with Umeyama on the (here: all) inliers, so both fits coincide to rounding.
        np.testing.assert_allclose(res.T, T_u, rtol=0, atol=1e-9)
        err_cpd, err_u = _pose_error(res.T, T_true), _pose_error(T_u, T_true)
        assert err_cpd[0] <= err_u[0] + 1e-9 and err_cpd[1] <= err_u[1] + 1e-9
        assert res.sigma2 > 0 and res.iterations >= 1


def test_cpd_shuffled_with_initial_guess():
    rng = np.random.default_rng(51)
    sigma = 0.1  # mm, iid
    for _ in range(5):
        T_true = _camera_pose(rng)
        perm = rng.permutation(len(BOARD))
        Y = _apply(T_true, BOARD[perm]) + sigma * rng.normal(size=BOARD.shape)
        res = rigid_cpd(BOARD, Y, initial=_perturb(T_true, rng))
        # Measured point m is model point perm[m].
        np.testing.assert_array_equal(res.correspondence, perm)
        # Least-squares pose from 54 points with 0.1 mm noise: translation σ ≈ 0.1/√54 ≈ 0.014 mm,
        # rotation σ ≈ 0.1 mm / 30 mm rms radius / √54 ≈ 5e-4 rad; 0.1 mm / 2e-3 rad are ≥ 4σ bounds.
        rot, tr = _pose_error(res.T, T_true)
        assert tr < 0.1 and rot < 2e-3, (rot, tr)
        # Equal to the ordered least-squares fit once the points are matched.
        inverse_perm = np.argsort(perm)
        np.testing.assert_allclose(res.T, umeyama(BOARD, Y[inverse_perm]), rtol=0, atol=1e-9)


def test_cpd_half_turn_symmetry_needs_the_initial_guess():
    """The 6×9 grid maps onto itself under a half turn about z; the guess picks the right one."""
    rng = np.random.default_rng(52)
    T_true = _camera_pose(rng)
    half = _transform(np.diag([-1.0, -1.0, 1.0]), np.zeros(3))
    perm = rng.permutation(len(BOARD))
    Y = _apply(T_true, BOARD[perm]) + 0.1 * rng.normal(size=BOARD.shape)
    good = rigid_cpd(BOARD, Y, initial=_perturb(T_true, rng))
    flipped = rigid_cpd(BOARD, Y, initial=_perturb(T_true @ half, rng))
    # Both are fits of the same data, a half turn apart (symmetric board, ≥ 4σ bounds as above).
    assert _pose_error(good.T, T_true)[0] < 2e-3
    assert _pose_error(flipped.T, T_true @ half)[0] < 2e-3
    assert np.all(good.correspondence != flipped.correspondence)


def test_cpd_with_outliers():
    rng = np.random.default_rng(53)
    sigma = 0.1
    n_out = round(0.1 * len(BOARD))  # 10 % outliers
    for _ in range(5):
        T_true = _camera_pose(rng)
        inliers = _apply(T_true, BOARD) + sigma * rng.normal(size=BOARD.shape)
        # Uniform in a box around the board (board frame: 80 × 50 mm, z = 0) → camera frame.
        box = rng.uniform([-70.0, -50.0, -30.0], [70.0, 50.0, 30.0], size=(n_out, 3))
        outliers = _apply(T_true, box)
        # Independent ground truth: how far each outlier is from any board corner.
        nearest = np.min(np.linalg.norm(box[:, None] - BOARD[None], axis=2), axis=1)
        assert nearest.min() > 2.0  # none is indistinguishable from a corner (seed-dependent)
        Y_all = np.concatenate([inliers, outliers])
        truth = np.concatenate([np.arange(len(BOARD)), -np.ones(n_out, dtype=int)])
        perm = rng.permutation(len(Y_all))
        Y, truth = Y_all[perm], truth[perm]

        res = rigid_cpd(BOARD, Y, initial=_perturb(T_true, rng))
        rot, tr = _pose_error(res.T, T_true)
        # Brief's bounds (translation < 0.2 mm, rotation < 2e-3 rad) are ≥ 4σ at 0.1 mm noise.
        assert tr < 0.2 and rot < 2e-3, (rot, tr)
        assert res.correspondence.shape == (len(Y),)
        np.testing.assert_array_equal(res.correspondence[truth == -1], -1)
        matched = res.correspondence[truth >= 0] == truth[truth >= 0]
        assert matched.sum() >= len(BOARD) - 1  # (nearly) all inliers matched right


def test_cpd_outliers_replacing_missing_corners():
    """As many spurious points as occluded corners: the one-to-one matching then pairs every
    outlier with some free model point, and only the distance test can reject it."""
    rng = np.random.default_rng(57)
    n_out = round(0.1 * len(BOARD))
    for _ in range(5):
        T_true = _camera_pose(rng)
        seen = np.sort(rng.choice(len(BOARD), size=len(BOARD) - n_out, replace=False))
        inliers = _apply(T_true, BOARD[seen]) + 0.1 * rng.normal(size=(len(seen), 3))
        box = rng.uniform([-70.0, -50.0, -30.0], [70.0, 50.0, 30.0], size=(n_out, 3))
        assert np.min(np.linalg.norm(box[:, None] - BOARD[None], axis=2)) > 2.0
        Y_all = np.concatenate([inliers, _apply(T_true, box)])
        truth = np.concatenate([seen, -np.ones(n_out, dtype=int)])
        perm = rng.permutation(len(Y_all))
        Y, truth = Y_all[perm], truth[perm]
        assert len(Y) == len(BOARD)

        res = rigid_cpd(BOARD, Y, initial=_perturb(T_true, rng))
        np.testing.assert_array_equal(res.correspondence[truth == -1], -1)
        got = res.correspondence[truth >= 0]
        lost = int(np.sum(got == -1))
        wrong = int(np.sum((got != truth[truth >= 0]) & (got != -1)))
        assert lost + wrong <= 1, f"{lost} of {len(seen)} true corners rejected, {wrong} mismatched"
        rot, tr = _pose_error(res.T, T_true)
        # The rotation error's norm has σ ≈ 0.1 mm / √(Σ r²) per axis ≈ 1.1e-3 rad for 49 corners
        # of this board, so 3.5e-3 is ≈ 3σ over 5 trials; the translation bound is > 10σ.
        assert tr < 0.2 and rot < 3.5e-3, (rot, tr)


@pytest.mark.parametrize("w", [-0.1, 1.0, 1.5])
def test_cpd_rejects_invalid_outlier_weight(w):
    Y = _apply(_camera_pose(np.random.default_rng(54)), BOARD)
    with pytest.raises(InputError, match="w"):
        rigid_cpd(BOARD, Y, w=w)


def test_cpd_accepts_w_zero():
    rng = np.random.default_rng(55)
    T_true = _camera_pose(rng)
    Y = _apply(T_true, BOARD) + 0.1 * rng.normal(size=BOARD.shape)
    res = rigid_cpd(BOARD, Y, w=0.0, initial=_perturb(T_true, rng))
    # Same ≥ 4σ bounds as the shuffled test.
    rot, tr = _pose_error(res.T, T_true)
    assert tr < 0.1 and rot < 2e-3


def test_cpd_rejects_too_few_points():
    with pytest.raises(InputError):
        rigid_cpd(BOARD[:2], BOARD[:2])


def test_cpd_result_is_rigid():
    rng = np.random.default_rng(56)
    T_true = _camera_pose(rng)
    Y = _apply(T_true, BOARD[rng.permutation(len(BOARD))]) + 0.1 * rng.normal(size=BOARD.shape)
    T = rigid_cpd(BOARD, Y, initial=_perturb(T_true, rng)).T
    assert se3.is_rigid(T, tol=1e-12)
