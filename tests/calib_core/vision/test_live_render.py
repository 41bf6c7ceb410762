"""The live simulator's renderer (calib_core.vision.render.LiveRenderer) against render_view.

LiveRenderer renders only a window around the board per frame and reuses the blurred window
while the board stands still; its pixels must still be render_view's (the renderer the
geometric tests in test_render.py check), with fresh noise in every frame.
"""

from __future__ import annotations

import numpy as np
import pytest

from calib_core.vision.render import LiveRenderer, board_texture, render_view

from .vision_support import rotvec_pose

ROWS, COLS, SQUARE = 6, 9, 10.0


POSES = [
    rotvec_pose(750, x=100),
    rotvec_pose(1200, 0, np.radians(-40), 40, 40, 0.3),
    rotvec_pose(800, np.radians(-30), np.radians(10), 100, -60, 2.5),
    rotvec_pose(600, np.radians(20), 0, 187, 140, 0.4),  # cut off by the image corner: the window is clipped
]


@pytest.mark.parametrize("k", range(len(POSES)))
def test_without_noise_the_pixels_are_render_views(stereo, k):
    """Noise 0: LiveRenderer's image equals render_view's to one grey level (rounding of the same
    float sums in another order), on both sides, and exactly almost everywhere."""
    live = LiveRenderer(stereo, ROWS, COLS, SQUARE, noise_sigma=0.0)
    tex = board_texture(ROWS, COLS, SQUARE)
    for side in ("left", "right"):
        a = live.render(POSES[k], side).astype(int)
        b = render_view(stereo, side, POSES[k], tex, noise_sigma=0.0).astype(int)
        assert np.abs(a - b).max() <= 1, side
        assert np.mean(a != b) < 1e-3, side


def test_standing_still_draws_fresh_noise(stereo):
    """The same pose twice: the board's window differs by fresh noise (the difference of two
    frames has σ ≈ 2·√2 grey levels), and its mean is that of a fresh render's."""
    live = LiveRenderer(stereo, ROWS, COLS, SQUARE, seed=3)
    T = POSES[0]
    first, second = live.render(T, "left"), live.render(T, "left")
    u, v = np.round(stereo.project(np.array([[0.0, 0.0, 0.0]]) @ T[:3, :3].T + T[:3, 3])[0][0]).astype(int)
    win = (slice(v - 40, v + 40), slice(u - 40, u + 40))  # inside the board
    diff = first[win].astype(float) - second[win].astype(float)
    assert 2.0 * np.sqrt(2) * 0.9 < diff.std() < 2.0 * np.sqrt(2) * 1.1
    fresh = LiveRenderer(stereo, ROWS, COLS, SQUARE, seed=4).render(T, "left")
    assert abs(second[win].astype(float).mean() - fresh[win].astype(float).mean()) < 0.5
    moved = live.render(rotvec_pose(750, x=101), "left")  # a new pose is rendered anew
    assert np.abs(moved[win].astype(float) - second[win].astype(float)).mean() > 2.0
