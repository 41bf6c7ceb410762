"""``/viewer``: where the 3D scene is served, and what it shows (a selected pose's corners)."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Response

from app.api.deps import CanRead, CanView, SessionsDep, ViewerDep
from app.api.schemas import SelectionIn, SelectionOut, ViewerOut
from app.errors import ViewerUnavailable
from app.services.inspection import pose_corners

router = APIRouter(prefix="/viewer", tags=["viewer"])


@router.get("")
def viewer_info(viewer: ViewerDep, _: CanRead) -> ViewerOut:
    """Where the 3D scene is served (``port`` None: the service runs without a viewer)."""
    return ViewerOut(
        port=None if viewer is None else viewer.port, selection=None if viewer is None else viewer.selection
    )


@router.put("/selection")
def select_in_viewer(body: SelectionIn, viewer: ViewerDep, sessions: SessionsDep, _: CanView) -> SelectionOut:
    """Show a pose's measured and predicted corners and the residuals between them in the 3D scene."""
    if viewer is None:
        raise ViewerUnavailable("the 3D viewer is not running (the service was started with --viewer-port 0)")
    c = pose_corners(sessions, body.session, body.index)
    label = f"pose {body.index} ({c['source']})"
    viewer.select_pose(label, np.asarray(c["measured_mm"]), np.asarray(c["predicted_mm"]))
    return SelectionOut(selection=label, rms_mm=c["rms_mm"], max_mm=c["max_mm"])


@router.delete("/selection", status_code=204)
def clear_viewer_selection(viewer: ViewerDep, _: CanView) -> Response:
    if viewer is not None:
        viewer.clear_selection()
    return Response(status_code=204)
