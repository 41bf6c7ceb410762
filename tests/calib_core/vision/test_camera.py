"""The stereo camera model and its file (contract §4): calib_core.vision.camera.

Geometry is checked against formulas written out here (pinhole, OpenCV's five-coefficient
distortion, the epipolar constraint), not against the module's own helpers.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calib_core.errors import InputError
from calib_core.vision.camera import StereoCamera
from calib_core.vision.detect import detect_board
from calib_core.vision.render import render_pair
from calib_core.vision.triangulate import sampson_distance

from .vision_support import COLS, ROWS, SQUARE, board_pose, corners_in_camera


@pytest.fixture(scope="module")
def points(stereo):
    """~2000 camera-frame points (mm) 0.6–1.5 m deep that both cameras see."""
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-250, 450, 4000), rng.uniform(-350, 350, 4000), rng.uniform(600, 1500, 4000)])
    left, right = stereo.project(X)
    keep = stereo.in_image(left) & stereo.in_image(right)
    assert keep.sum() > 1500
    return X[keep]


# ----------------------------------------------------------------------------------- file
def _write(path, camera: StereoCamera, **override):
    """A stereo YAML as cv2.FileStorage writes it; ``key=None`` leaves a key out."""
    values = {
        "image_width": camera.width,
        "image_height": camera.height,
        "M1": camera.M1,
        "D1": camera.D1.reshape(1, -1),
        "M2": camera.M2,
        "D2": camera.D2.reshape(1, -1),
        "R": camera.R,
        "T": camera.T.reshape(3, 1),
    }
    values.update(override)
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in values.items():
        if value is not None:
            fs.write(key, value)
    fs.release()
    return path


def test_save_load_round_trip(stereo, tmp_path):
    """Every array comes back bit for bit (FileStorage writes doubles with 17 digits)."""
    path = tmp_path / "stereo.yaml"
    stereo.save(path)
    assert not list(tmp_path.glob(".*tmp*")), "the temporary file of the atomic write was left behind"
    loaded = StereoCamera.load(path)
    assert loaded.image_size == stereo.image_size == (1280, 960)
    for key in ("M1", "D1", "M2", "D2", "R", "T"):
        np.testing.assert_array_equal(getattr(loaded, key), getattr(stereo, key), err_msg=key)
    # The file is the contract's: plain OpenCV keys, readable without this package.
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    np.testing.assert_array_equal(fs.getNode("T").mat().ravel(), stereo.T)
    assert int(fs.getNode("image_width").real()) == 1280
    fs.release()


def test_load_a_file_written_by_plain_opencv(stereo, tmp_path):
    """A file another tool wrote with cv2.FileStorage (D as a column, T as 3×1) loads too."""
    path = _write(tmp_path / "other.yaml", stereo, D1=stereo.D1.reshape(-1, 1), D2=stereo.D2.reshape(-1, 1))
    loaded = StereoCamera.load(path)
    np.testing.assert_array_equal(loaded.D1, stereo.D1)
    np.testing.assert_array_equal(loaded.T, stereo.T)


BAD_FILES = {
    # name: (override of the written keys, fragment of the expected message)
    "missing key T": ({"T": None}, "missing key 'T'"),
    "missing key M2": ({"M2": None}, "missing key 'M2'"),
    "NaN in M1": ({"M1": np.array([[np.nan, 0, 639.5], [0, 1800, 479.5], [0, 0, 1]])}, "non-finite"),
    "inf in T": ({"T": np.array([[np.inf], [0.0], [0.0]])}, "non-finite"),
    "M1 is 2x2": ({"M1": np.eye(2)}, "M1 must be 3×3"),
    "D1 has 3 coefficients": ({"D1": np.zeros((1, 3))}, "D1 must have"),
    "zero baseline": ({"T": np.zeros((3, 1))}, "baseline"),
    "R is a reflection": ({"R": np.diag([1.0, 1.0, -1.0])}, "not a rotation"),
    "R is scaled": ({"R": 1.01 * np.eye(3)}, "not a rotation"),
    "negative focal length": ({"M2": np.diag([-1795.0, 1795.0, 1.0])}, "intrinsic matrix"),
    "zero image width": ({"image_width": 0}, "image size must be positive"),
    # A key that is there but holds the wrong kind of value.
    "M1 is a number": ({"M1": 5.0}, "M1"),
    "image_width is text": ({"image_width": "wide"}, "image_width"),
}


@pytest.mark.parametrize("case", list(BAD_FILES))
def test_load_refuses_a_bad_file_with_a_clear_input_error(stereo, tmp_path, case):
    override, fragment = BAD_FILES[case]
    path = _write(tmp_path / "bad.yaml", stereo, **override)
    with pytest.raises(InputError) as info:
        StereoCamera.load(path)
    message = str(info.value)
    assert fragment in message, message
    assert str(path) in message, f"the message should name the file: {message}"


def _not_filestorage(tmp_path, kind):
    path = tmp_path / f"{kind}.yaml"
    if kind == "random bytes":
        path.write_bytes(np.random.default_rng(0).bytes(3000))
    elif kind == "a PNG":
        path = tmp_path / "image.png"
        cv2.imwrite(str(path), np.zeros((20, 30), np.uint8))
    elif kind == "an empty file":
        path.write_bytes(b"")
    elif kind == "plain YAML":
        path.write_text("camera: left\nfocal: 1800\n")
    return path


@pytest.mark.parametrize("kind", ["random bytes", "a PNG", "an empty file", "plain YAML"])
def test_load_refuses_a_file_that_is_not_a_stereo_file(tmp_path, kind):
    """Not a FileStorage file at all: InputError (never cv2.error, SystemError or a traceback)."""
    path = _not_filestorage(tmp_path, kind)
    with pytest.raises(InputError) as info:
        StereoCamera.load(path)
    assert str(path) in str(info.value)
    if kind != "plain YAML":  # plain YAML is valid FileStorage input; it just lacks the keys
        assert "not an OpenCV FileStorage file" in str(info.value)
    else:
        assert "missing key" in str(info.value)


def test_load_refuses_a_missing_file_and_a_folder(tmp_path):
    for path in (tmp_path / "nowhere.yaml", tmp_path):
        with pytest.raises(InputError, match="no such stereo camera file"):
            StereoCamera.load(path)


def test_from_arrays_validates_like_load(stereo):
    args = dict(image_size=stereo.image_size, M1=stereo.M1, D1=stereo.D1, M2=stereo.M2, D2=stereo.D2, R=stereo.R)
    with pytest.raises(InputError, match="baseline"):
        StereoCamera.from_arrays(**args, T=[1e-9, 0, 0])
    with pytest.raises(InputError, match="T must have 3 elements"):
        StereoCamera.from_arrays(**args, T=[1.0, 0.0])
    ok = StereoCamera.from_arrays(**args, T=[-200.0, 0.0, 0.0])
    assert ok.baseline_mm == pytest.approx(200.0)


# ----------------------------------------------------------------------------- geometry
def test_project_without_distortion_is_the_pinhole_formula(stereo, points):
    """u = fx X/Z + cx, v = fy Y/Z + cy in each camera, the right one at x_r = R x_l + T (1e-9 px)."""
    left, right = stereo.project(points, distort=False)
    Xr = points @ stereo.R.T + stereo.T
    for px, M, Xc in ((left, stereo.M1, points), (right, stereo.M2, Xr)):
        u = M[0, 0] * Xc[:, 0] / Xc[:, 2] + M[0, 1] * Xc[:, 1] / Xc[:, 2] + M[0, 2]
        v = M[1, 1] * Xc[:, 1] / Xc[:, 2] + M[1, 2]
        np.testing.assert_allclose(px, np.column_stack([u, v]), atol=1e-9)


def test_project_with_distortion_is_opencvs_five_coefficient_model(stereo, points):
    """(k1, k2, p1, p2, k3) written out (Brown–Conrady); 1e-9 px. A swapped p1/p2 moves ≥ 0.1 px."""
    left, right = stereo.project(points)
    Xr = points @ stereo.R.T + stereo.T
    for px, M, D, Xc in ((left, stereo.M1, stereo.D1, points), (right, stereo.M2, stereo.D2, Xr)):
        k1, k2, p1, p2, k3 = D
        x, y = Xc[:, 0] / Xc[:, 2], Xc[:, 1] / Xc[:, 2]
        r2 = x * x + y * y
        radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        np.testing.assert_allclose(px, np.column_stack([M[0, 0] * xd + M[0, 2], M[1, 1] * yd + M[1, 2]]), atol=1e-9)
    # The distortion is not negligible (so the check above means something): up to tens of px.
    ideal, _ = stereo.project(points, distort=False)
    assert np.abs(left - ideal).max() > 5.0


def test_undistort_pixels_inverts_the_distortion(stereo, points):
    """undistort_pixels(project(X)) = project(X, distort=False) to 1e-6 px over both images."""
    left, right = stereo.project(points)
    ideal_l, ideal_r = stereo.project(points, distort=False)
    assert np.abs(stereo.undistort_pixels(left, "left") - ideal_l).max() < 1e-6
    assert np.abs(stereo.undistort_pixels(right, "right") - ideal_r).max() < 1e-6
    # Each side uses its own intrinsics and distortion: the left's on the right pixels is off.
    assert np.abs(stereo.undistort_pixels(right, "left") - ideal_r).max() > 0.5


def test_fundamental_matrix_satisfies_the_epipolar_constraint(stereo, points):
    """x_rᵀ F x_l = 0 for ideal projections: Sampson distance < 1e-6 px. Control: a 1 px vertical
    shift of the right pixel (off its epipolar line, which is nearly horizontal) gives ≈ 0.5 px."""
    ul, ur = stereo.project(points, distort=False)
    F = stereo.fundamental_matrix
    xl = np.column_stack([ul, np.ones(len(ul))])
    xr = np.column_stack([ur, np.ones(len(ur))])
    algebraic = np.einsum("ni,ij,nj->n", xr, F, xl)  # |F| = 1: relative to |x_r| |x_l|
    assert np.max(np.abs(algebraic) / (np.linalg.norm(xr, axis=1) * np.linalg.norm(xl, axis=1))) < 1e-12
    assert sampson_distance(F, ul, ur).max() < 1e-6
    shifted = sampson_distance(F, ul, ur + [0.0, 1.0])
    assert np.all(np.abs(shifted - 1 / np.sqrt(2)) < 0.05)
    assert np.linalg.norm(F) == pytest.approx(1.0)


def test_to_right_and_baseline(stereo):
    """The right camera's centre is at −Rᵀ T = (≈ +200, 0, 0) mm in the left frame."""
    centre = -stereo.R.T @ stereo.T
    np.testing.assert_allclose(stereo.to_right(centre[None])[0], 0.0, atol=1e-12)
    assert centre[0] == pytest.approx(200.0, rel=1e-3)
    assert stereo.baseline_mm == pytest.approx(200.0)


def test_in_image_margin(stereo):
    """Pixel centres 0 … width−1 (OpenCV), ``margin`` px inside that."""
    px = np.array([[0.0, 0.0], [1279.0, 959.0], [-0.1, 10.0], [10.0, 959.5], [5.0, 5.0]])
    assert stereo.in_image(px).tolist() == [True, True, False, False, True]
    assert stereo.in_image(px, margin=5.0).tolist() == [False, False, False, False, True]


def test_rectification_puts_both_projections_on_one_row(stereo, points):
    """cv2.undistortPoints with (R1, P1) / (R2, P2) of ``rectification`` on projected pixels:
    the two images of a point share a row (|Δy| < 0.5 px; exact geometry gives ~1e-7)."""
    rect = stereo.rectification
    left, right = stereo.project(points)
    a = cv2.undistortPoints(left.reshape(-1, 1, 2), stereo.M1, stereo.D1, R=rect["R1"], P=rect["P1"]).reshape(-1, 2)
    b = cv2.undistortPoints(right.reshape(-1, 1, 2), stereo.M2, stereo.D2, R=rect["R2"], P=rect["P2"]).reshape(-1, 2)
    assert np.abs(a[:, 1] - b[:, 1]).max() < 0.5
    disparity = a[:, 0] - b[:, 0]
    assert (disparity > 0).all()  # the right camera sits at +x: points shift left in it


def test_rectify_images_aligns_the_board_rows(stereo):
    """rectify() on a rendered pair: the corners found in the two rectified images share rows
    (|Δy| < 0.5 px; detection noise is ≈ 0.05 px)."""
    T = board_pose(100, -20, 800, spin=0.5, tilt=0.35, tilt_axis=2.0)
    left, right = render_pair(stereo, T, ROWS, COLS, SQUARE, rng=np.random.default_rng(3))
    rl, rr = stereo.rectify(left, right)
    assert rl.shape == left.shape and rr.shape == right.shape
    dl, dr = detect_board(rl, ROWS, COLS), detect_board(rr, ROWS, COLS)
    assert dl.ok and dr.ok, (dl.reason, dr.reason)
    assert np.abs(dl.corners[:, 1] - dr.corners[:, 1]).max() < 0.5


def test_undistort_image_matches_the_pinhole_projection(stereo):
    """Corners found in undistort_image(left) lie at project(X, distort=False) (< 0.3 px; the
    distortion moves these corners by several px, detection noise is ≈ 0.05 px)."""
    T = board_pose(-150, 150, 800, spin=0.2, tilt=0.3)  # off-centre, where distortion is large
    assert stereo.in_image(stereo.project(corners_in_camera(T))[0], margin=30).all()
    left, _ = render_pair(stereo, T, ROWS, COLS, SQUARE, rng=np.random.default_rng(4))
    ideal, _ = stereo.project(corners_in_camera(T), distort=False)
    distorted, _ = stereo.project(corners_in_camera(T))
    assert np.abs(distorted - ideal).max() > 3.0
    det = detect_board(stereo.undistort_image(left, "left"), ROWS, COLS)
    assert det.ok, det.reason
    assert np.linalg.norm(det.corners - ideal, axis=1).max() < 0.3


@pytest.mark.parametrize("n_coefficients", [4, 5, 8, 12, 14])
def test_project_distorted_is_opencvs_model(n_coefficients):
    """The numpy projection the planner and the renderer use equals ``cv2.projectPoints`` for every
    distortion length OpenCV accepts (strong coefficients, points far off axis, a point at Z = 0
    and points behind the camera, where OpenCV's formula still gives a number)."""
    from calib_core.vision.camera import project_distorted

    rng = np.random.default_rng(n_coefficients)
    M = np.array([[1400.0, 0.0, 655.0], [0.0, 1390.0, 470.0], [0.0, 0.0, 1.0]])
    D = rng.normal(0, [0.3, 0.2, 0.01, 0.01, 0.1, 0.3, 0.2, 0.1, 0.01, 0.01, 0.01, 0.01, 0.02, 0.02])[:n_coefficients]
    X = np.column_stack([rng.uniform(-600, 600, 500), rng.uniform(-500, 500, 500), rng.uniform(300, 2000, 500)])
    X[:5, 2] *= -1
    X[5, 2] = 0.0
    expected, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), M, D)
    np.testing.assert_allclose(project_distorted(X, M, D), expected.reshape(-1, 2), rtol=1e-12, atol=1e-8)
