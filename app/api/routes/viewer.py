"""``/viewer``: where the 3D scene is served, and what it shows (a selected pose's corners, a
registration of the patient's anatomy)."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Response

from app.api.deps import CanRead, CanView, ModelsDep, RegistrationsDep, SessionsDep, ViewerDep
from app.api.schemas import SelectionIn, SelectionOut, ViewerOut, ViewerRegistrationIn, ViewerRegistrationOut
from app.errors import ViewerUnavailable
from app.services.inspection import pose_corners
from app.viewer import PROXY_PATH
from calib_core.errors import InputError

router = APIRouter(prefix="/viewer", tags=["viewer"])


@router.get("")
def viewer_info(viewer: ViewerDep, _: CanRead) -> ViewerOut:
    """Where the 3D scene is served: ``path`` on this service (``/viewer/``, with a ticket or the
    bearer header), ``port`` the loopback viser server behind it (both None: no viewer)."""
    if viewer is None:
        return ViewerOut(port=None, selection=None, registration=None, path=None)
    # The port is viser's loopback one; browsers load the scene from ``path`` (behind the tokens).
    return ViewerOut(port=viewer.port, selection=viewer.selection, registration=viewer.registration, path=PROXY_PATH)


def _require(viewer):
    if viewer is None:
        raise ViewerUnavailable("the 3D viewer is not running (the service was started with --viewer-port 0)")
    return viewer


@router.put("/selection")
def select_in_viewer(body: SelectionIn, viewer: ViewerDep, sessions: SessionsDep, _: CanView) -> SelectionOut:
    """Show a pose's measured and predicted corners and the residuals between them in the 3D scene."""
    _require(viewer)
    c = pose_corners(sessions, body.session, body.index)
    label = f"pose {body.index} ({c['source']})"
    viewer.select_pose(label, np.asarray(c["measured_mm"]), np.asarray(c["predicted_mm"]))
    return SelectionOut(selection=label, rms_mm=c["rms_mm"], max_mm=c["max_mm"])


@router.delete("/selection", status_code=204)
def clear_viewer_selection(viewer: ViewerDep, _: CanView) -> Response:
    if viewer is not None:
        viewer.clear_selection()
    return Response(status_code=204)


@router.put("/registration")
def show_registration_in_viewer(
    body: ViewerRegistrationIn, viewer: ViewerDep, registrations: RegistrationsDep, models: ModelsDep, _: CanView
) -> ViewerRegistrationOut:
    """Show a stored registration in the 3D scene: its bone model placed at ``T_camera_model``,
    the fiducials' residuals, surface points, predicted-TRE spheres and check points (404 for an
    unknown registration). The dashboard calls it after a fit and after an accept."""
    _require(viewer)
    reg = registrations.get(body.id)
    V = F = None
    if reg.get("model_id") is not None:
        V, F = models.mesh(reg["model_id"])
    label = f"registration {reg['id']} ({reg['state']})"
    try:
        viewer.show_registration(reg, V, F, label=label)
    except ValueError as exc:  # a stored answer the scene cannot draw: say why, change nothing
        raise InputError(f"registration {reg['id']} cannot be drawn: {exc}") from None
    return ViewerRegistrationOut(registration=label, id=reg["id"], state=reg["state"], mesh=V is not None)


@router.delete("/registration", status_code=204)
def clear_viewer_registration(viewer: ViewerDep, _: CanView) -> Response:
    if viewer is not None:
        viewer.clear_registration()
    return Response(status_code=204)
