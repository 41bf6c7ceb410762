"""Registration of the patient's anatomy (contract §9): paired fiducials, bone surface, predicted TRE.

``T_camera_model`` maps the bone model's (CT) frame into the camera frame. The entry point is
:func:`register`; the parts are usable alone:

- :mod:`.paired`: paired-point rigid registration, unweighted (Arun/Umeyama, no reflection) and
  weighted by per-point covariances (Gauss–Newton on SE(3)), with the pose covariance;
- :mod:`.tre`: FLE from FRE, Fitzpatrick's predicted TRE (eq. 46, derived), TRE covariance;
- :mod:`.guards`: refused and warned-about fiducial configurations;
- :mod:`.mesh`: mesh files through trimesh, exact closest points;
- :mod:`.surface`: trimmed point-to-plane ICP from several starts, plain ICP for comparison;
- :mod:`.phantom`: a simulated patient (a bone-like mesh with known truth).
"""

from .mesh import SurfaceIndex, load_mesh, mesh_from_arrays
from .paired import register_paired, register_weighted
from .register import RESULT_FORMAT, Registration, register
from .surface import icp_point_to_point, refine_surface
from .tre import fitzpatrick_tre, fle_from_fre

__all__ = [
    "RESULT_FORMAT",
    "Registration",
    "SurfaceIndex",
    "fitzpatrick_tre",
    "fle_from_fre",
    "icp_point_to_point",
    "load_mesh",
    "mesh_from_arrays",
    "refine_surface",
    "register",
    "register_paired",
    "register_weighted",
]
