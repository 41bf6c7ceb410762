"""The dashboard's live thumbnail: both camera images with the detected chessboard drawn.

The detection is the front end's own (:func:`calib_core.vision.detect.detect_board`, the same
corner order and checks a capture uses), so "the board is seen" here means a capture would find
it too.
"""

from __future__ import annotations

import cv2
import numpy as np

from calib_core.robot import HybridRobot
from calib_core.vision.charuco import detect_charuco
from calib_core.vision.detect import detect_board

JPEG_QUALITY = 80


def preview_jpeg(frame, robot: HybridRobot, width: int) -> tuple[bytes, dict[str, tuple[str, str]]]:
    """``(JPEG bytes, {"left"|"right": (status, reason)})`` for a stereo frame.

    Each image is scaled to ``width`` px (aspect kept) and drawn side by side; found corners are
    drawn in OpenCV's pattern colours (the first corner marked), a missed board is said in red."""
    rows, cols = robot.pattern_rows, robot.pattern_cols
    tiles, status = [], {}
    for side, image in (("left", frame.left), ("right", frame.right)):
        if robot.charuco is not None:  # the ChArUco detector a capture uses; corners drawn with their ids
            det = detect_charuco(image, robot.charuco)
            extra = f"{len(det.ids)} corners" if det.ok else ""
            status[side] = (det.status, det.reason or extra)
        else:
            det = detect_board(image, rows, cols)
            status[side] = (det.status, det.reason)
        scale = width / image.shape[1]
        tile = cv2.resize(image, (width, round(image.shape[0] * scale)), interpolation=cv2.INTER_AREA)
        tile = cv2.cvtColor(tile, cv2.COLOR_GRAY2BGR) if tile.ndim == 2 else tile
        if det.ok and robot.charuco is not None:
            corners = (det.corners * scale).astype(np.float32).reshape(-1, 1, 2)
            cv2.aruco.drawDetectedCornersCharuco(tile, corners, None, (0, 200, 0))  # no id labels: legible
        elif det.ok:
            corners = (det.corners * scale).astype(np.float32).reshape(-1, 1, 2)
            cv2.drawChessboardCorners(tile, (cols, rows), corners, True)
        else:
            cv2.putText(tile, f"{side}: {det.status}", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (40, 40, 230), 2)
        tiles.append(tile)
    gap = np.full((tiles[0].shape[0], 4, 3), 255, np.uint8)
    ok, buf = cv2.imencode(".jpg", np.hstack([tiles[0], gap, tiles[1]]), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes(), status


def board_label(robot: HybridRobot) -> str:
    """The board the camera looks for, in words (the dashboard shows it): ``"ChArUco DICT_5X5_100,
    8 x 11 squares of 8 mm, markers 6 mm"`` or ``"chessboard, 6 x 9 inner corners"``."""
    c = robot.charuco
    if c is not None:
        return f"ChArUco {c.dictionary}, {c.rows} x {c.cols} squares of {c.square_mm:g} mm, markers {c.marker_mm:g} mm"
    if robot.pattern_rows is None:
        return f"{len(robot.pattern)} pattern points"
    return f"chessboard, {robot.pattern_rows} x {robot.pattern_cols} inner corners"
