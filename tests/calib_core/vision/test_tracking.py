"""Camera sources and the live tracking loop: calib_core.vision.tracking.

The synthetic source renders real frames at poses from a trajectory, timestamped by an injected
clock (one frame every 1/30 s), so every frame's true pose is known.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calib_core.errors import InputError
from calib_core.formats import default_robot
from calib_core.vision.tracking import (
    CameraError,
    FolderSource,
    SyntheticSource,
    TrackedPose,
    Tracker,
    open_source,
    track,
)

from .vision_support import COLS, PATTERN, ROWS, SQUARE, board_pose, in_both, pose_error

FPS = 30.0


class FrameClock:
    """An injected clock: 0, 1/30, 2/30, … s, one tick per call (SyntheticSource reads it once a frame)."""

    def __init__(self, dt: float = 1 / FPS):
        self.t, self.dt = -1 / FPS, dt

    def __call__(self) -> float:
        self.t += self.dt
        return self.t


def smooth(t: float) -> np.ndarray:
    """A slow, smooth motion in front of the rig: ~20 mm and ~10° per second."""
    return board_pose(
        100 + 20 * np.sin(t), 10 * np.cos(t), 850 + 30 * np.sin(0.5 * t), spin=0.3 * t, tilt=0.2, tilt_axis=0.7 * t
    )


def frame_index(t: float) -> int:
    return round(t * FPS)


def test_smooth_trajectory_stays_visible(stereo):
    for k in range(40):
        assert in_both(stereo, smooth(k / FPS), margin=30), k


@pytest.fixture(scope="module")
def smooth_run(stereo):
    source = SyntheticSource(stereo, ROWS, COLS, SQUARE, smooth, clock=FrameClock(), seed=1)
    return list(track(source, Tracker(stereo, PATTERN, ROWS, COLS), max_frames=15))


def test_every_frame_of_a_smooth_motion_is_tracked(smooth_run):
    """Every frame valid, timestamps from the injected clock, most frames by prediction (the
    board moves < 1 px a frame, so the corners refined in place are accepted)."""
    assert len(smooth_run) == 15
    assert all(r.valid for r in smooth_run), [(r.status, r.reason) for r in smooth_run if not r.valid]
    np.testing.assert_allclose([r.timestamp for r in smooth_run], np.arange(15) / FPS, atol=1e-12)
    assert smooth_run[0].method == "full"  # nothing known yet
    predicted = sum(r.method == "predicted" for r in smooth_run)
    assert predicted >= 12, [r.method for r in smooth_run]


def test_tracked_poses_are_accurate(smooth_run):
    """Board origin < 0.1 mm, rotation < 3e-3 rad from the true pose of each frame's timestamp.

    The tracker does not refine on the pixels (refine=False); its pose covariance predicts a
    rotation std of ≈ 4e-4 rad here (σ ≈ 0.03 px at 0.85 m): 3e-3 is > 5σ (measured max 1.5e-3,
    in the first, fully detected frame)."""
    for r in smooth_run:
        dt, dr = pose_error(r.T_camera_platform, smooth(r.timestamp))
        assert dt < 0.1 and dr < 3e-3, (frame_index(r.timestamp), r.method, dt, dr)
        assert r.covariance.shape == (6, 6)
        assert np.all(np.linalg.eigvalsh(r.covariance) > 0)


def test_tracked_pose_age_and_freshness():
    p = TrackedPose(timestamp=10.0, valid=True, T_camera_platform=np.eye(4))
    assert p.age(10.25) == pytest.approx(0.25)
    assert p.fresh(10.25, max_age_s=0.5)
    assert p.fresh(10.5, max_age_s=0.5)  # at the limit: still fresh
    assert not p.fresh(10.51, max_age_s=0.5)
    invalid = TrackedPose(timestamp=10.0, valid=False, status="not_found")
    assert not invalid.fresh(10.0, max_age_s=1.0)
    assert invalid.T_camera_platform is None


def _run_with_gap(stereo, hidden, hide):
    """10 frames of the smooth motion with the board hidden in frames ``hidden``."""

    def pose_at(t):
        return hide(t) if frame_index(t) in hidden else smooth(t)

    source = SyntheticSource(stereo, ROWS, COLS, SQUARE, pose_at, clock=FrameClock(), seed=2)
    return list(track(source, Tracker(stereo, PATTERN, ROWS, COLS), max_frames=10))


def _check_gap(results, hidden):
    for r in results:
        k = frame_index(r.timestamp)
        if k in hidden:
            assert not r.valid, (
                f"frame {k}: the board is gone but the tracker reports a valid pose (method {r.method!r}), "
                f"{pose_error(r.T_camera_platform, smooth(r.timestamp))[0]:.2f} mm from where the board was"
            )
            assert r.status in ("not_found", "partial", "blurred", "ambiguous", "mismatch") and r.reason
            assert r.T_camera_platform is None
        else:
            assert r.valid, (k, r.status, r.reason)
            assert pose_error(r.T_camera_platform, smooth(r.timestamp))[0] < 0.1
    after = next(r for r in results if frame_index(r.timestamp) == max(hidden) + 1)
    assert after.method in ("full", "window"), after.method


def test_a_hidden_board_gives_invalid_frames_and_tracking_recovers(stereo):
    """pose_at returns None (the source shows an empty frame) for frames 4 and 5: those are
    invalid with a status, and frame 6 finds the board again by detection."""
    hidden = {4, 5}
    _check_gap(_run_with_gap(stereo, hidden, lambda t: None), hidden)


def test_a_board_leaving_the_view_gives_invalid_frames(stereo):
    """The board moved far out of the view (the frame shows only the noisy background)."""
    hidden = {4, 5}

    def away(t):
        T = smooth(t)
        T[0, 3] += 5000.0
        return T

    _check_gap(_run_with_gap(stereo, hidden, away), hidden)


def test_reset_forgets_the_board(stereo):
    source = SyntheticSource(stereo, ROWS, COLS, SQUARE, smooth, clock=FrameClock(), seed=3)
    tracker = Tracker(stereo, PATTERN, ROWS, COLS)
    assert tracker.process(source.read()).method == "full"
    assert tracker.process(source.read()).method == "predicted"
    tracker.reset()
    assert tracker.process(source.read()).method == "full"


def test_tracker_refuses_a_symmetric_board(stereo):
    with pytest.raises(InputError):
        Tracker(stereo, PATTERN[:48], 6, 8)


def test_track_yields_max_frames_results(stereo):
    source = SyntheticSource(stereo, ROWS, COLS, SQUARE, lambda t: None, clock=FrameClock(), seed=4)
    results = list(track(source, Tracker(stereo, PATTERN, ROWS, COLS), max_frames=3))
    assert len(results) == 3
    assert [frame_index(r.timestamp) for r in results] == [0, 1, 2]


# ---------------------------------------------------------------------------- folder source
def test_folder_source_replays_simulated_images_in_order(simulated, stereo):
    """FolderSource on ``simulate --images``'s folder: 20 pairs in name order, timestamps k/fps,
    the images as written, and the tracker finds the board in each, at the true pose.

    Poses jump between these frames (1.0–1.8 m deep, tilts up to 60°): prediction must not be
    accepted on a different pose. Bounds: board origin < 0.2 mm, rotation < 5e-3 rad (depth σ
    at 1.8 m is ≈ 0.3 mm per corner; measured max 0.07 mm, 2.2e-3 rad, without refinement)."""
    truth = np.array(simulated["truth"]["T_camera_platform"])
    source = FolderSource(simulated["images"], fps=10.0)
    assert [name for name, _, _ in source.pairs] == [f"pose_{i:03d}" for i in range(20)]
    first = source.read()
    np.testing.assert_array_equal(first.left, cv2.imread(str(simulated["images"] / "pose_000_left.png"), 0))
    np.testing.assert_array_equal(first.right, cv2.imread(str(simulated["images"] / "pose_000_right.png"), 0))
    source = FolderSource(simulated["images"], fps=10.0)
    results = list(track(source, Tracker(stereo, default_robot().pattern, ROWS, COLS)))
    assert len(results) == 20
    np.testing.assert_allclose([r.timestamp for r in results], np.arange(20) / 10.0)
    for k, (r, T) in enumerate(zip(results, truth, strict=True)):
        assert r.valid, (k, r.status, r.reason)
        dt, dr = pose_error(r.T_camera_platform, T)
        assert dt < 0.2 and dr < 5e-3, (k, r.method, dt, dr)
    assert source.read() is None  # ran dry


def test_open_source(simulated):
    src = open_source(f"folder:{simulated['images']}", fps=5.0)
    assert isinstance(src, FolderSource) and len(src.pairs) == 20
    with pytest.raises(CameraError, match="cannot open"):
        open_source("device:99")
    with pytest.raises(InputError, match="unknown camera source"):
        open_source("bogus:x")
    with pytest.raises(InputError, match="one or two devices"):
        open_source("device:1,2,3")
    with pytest.raises(InputError, match="not a folder"):
        open_source("folder:/nonexistent/frames")


def test_camera_error_is_a_hybridcal_error():
    from calib_core.errors import HybridCalError

    assert issubclass(CameraError, HybridCalError) and not issubclass(CameraError, InputError)
