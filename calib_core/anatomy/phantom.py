"""A simulated patient for tests and benchmarks: a bone-like mesh with known truth.

:func:`bone_mesh` is a distal-femur-like closed surface (model/CT frame, mm): a bent shaft of
radius ~12 mm, 200 mm long along +z, ending in two unequal condyles at +z and a smaller offset
bulge at −z, so that it has no symmetry a surface registration could slide along. It is a
deformed UV sphere (``trimesh.creation.uv_sphere``), subdivided to even triangles.

:class:`Patient` places it in the camera frame (``T_camera_model``, ~800 mm in front of the
camera, as the stereo rig sees the field), with fiducials (bone screws) on the distal end,
targets near them and far from them, and stereo-like noise: σ along the line of sight from the
camera's origin ``depth_ratio`` times the lateral σ.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .. import se3
from ..se3 import Array
from .paired import transform_points


def _bone_radius(z: Array, phi: Array) -> Array:
    """Radius (mm) of the bone's cross-section at normalised height z ∈ [−1, 1], angle phi."""
    condyles = 14.0 * np.exp(-(((z - 0.78) / 0.16) ** 2)) * (1 + 0.35 * np.cos(2 * phi) + 0.25 * np.cos(phi))
    head = 7.0 * np.exp(-(((z + 0.8) / 0.13) ** 2)) * (1 + 0.6 * np.cos(phi - 1.0))
    return 12.0 + condyles + head + 1.5 * np.sin(3 * phi + 2 * z)  # ridges: no axial symmetry


def bone_mesh(rings: int = 40, segments: int = 42, length_mm: float = 200.0, max_edge_mm: float | None = 2.1):
    """The phantom bone (``trimesh.Trimesh``, model frame, mm); the defaults give ~50 000 triangles.

    The deformed sphere is subdivided (``trimesh.remesh.subdivide_to_size``) until no edge is
    longer than ``max_edge_mm`` (``None``: not at all), so the triangles are about even."""
    import trimesh

    sphere = trimesh.creation.uv_sphere(radius=1.0, count=[rings, segments])
    x, y, z = sphere.vertices.T
    phi = np.arctan2(y, x)
    blunt = np.clip(1 - np.abs(z) ** 4, 0.0, 1.0) ** 0.25  # flattened ends: (1 − |z|⁴)^¼
    r = _bone_radius(z, phi) * blunt
    V = np.column_stack([r * np.cos(phi) + 8.0 * z**2, r * np.sin(phi), 0.5 * length_mm * z])
    mesh = trimesh.Trimesh(vertices=V, faces=sphere.faces, process=True)
    if max_edge_mm is not None:
        V, F = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=max_edge_mm)
        mesh = trimesh.Trimesh(vertices=V, faces=F, process=True)
    return mesh


def default_T_camera_model() -> Array:
    """The phantom's pose in the camera frame: ~800 mm along the optical axis, turned obliquely."""
    return se3.make_transform(se3.exp_so3([0.6, -1.9, 0.4]), [20.0, -35.0, 800.0])


@dataclass
class Patient:
    """A bone in the camera frame with fiducials, targets and a noise model (all mm)."""

    mesh: object = field(default_factory=bone_mesh)  # trimesh.Trimesh, model frame
    T_camera_model: Array = field(default_factory=default_T_camera_model)
    n_fiducials: int = 6
    seed: int = 0
    fiducials_model: Array = field(init=False)  # (N, 3)
    targets_model: dict = field(init=False)  # name -> (3,)

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        V = np.asarray(self.mesh.vertices)
        # Bone screws spread over the distal end (z > 40 mm), picked far apart (farthest-point order).
        pool = V[V[:, 2] > 40.0]
        chosen = [pool[rng.integers(len(pool))]]
        for _ in range(self.n_fiducials - 1):
            d = np.min(np.linalg.norm(pool[:, None] - np.asarray(chosen)[None], axis=2), axis=1)
            chosen.append(pool[np.argmax(d)])
        self.fiducials_model = np.asarray(chosen)
        c = self.fiducials_model.mean(axis=0)
        self.targets_model = {
            "near": c + np.array([2.0, -3.0, 5.0]),  # inside the condyles, among the fiducials
            "mid": np.array([0.0, 0.0, 0.0]),  # mid-shaft, ~80 mm from them
            "far": np.array([0.0, 0.0, -90.0]),  # the proximal end, ~170 mm from them
        }

    @property
    def fiducials_camera(self) -> Array:
        return transform_points(self.T_camera_model, self.fiducials_model)

    def surface_points_model(self, n: int, rng: np.random.Generator, *, z_min: float = 20.0) -> Array:
        """``n`` points on the exposed distal part of the surface (z > ``z_min``, the anterior half
        x > −5 mm: what a surgeon can reach with the pointer), model frame."""
        import trimesh

        pts, _ = trimesh.sample.sample_surface(self.mesh, 40 * n, seed=int(rng.integers(2**31)))
        pts = pts[(pts[:, 2] > z_min) & (pts[:, 0] > -5.0)]
        return pts[rng.choice(len(pts), size=n, replace=False)]

    def stereo_covariances(self, points_camera: Array, lateral_mm: float, depth_ratio: float) -> Array:
        """Stereo-like covariances (N, 3, 3): σ_depth = ``depth_ratio`` · σ_lateral along the ray
        from the camera's origin, σ_lateral across it (per axis)."""
        u = points_camera / np.linalg.norm(points_camera, axis=-1, keepdims=True)
        uu = u[..., :, None] * u[..., None, :]
        return lateral_mm**2 * (np.eye(3) + (depth_ratio**2 - 1) * uu)

    def camera_covariances(self, points_camera: Array, camera=None, *, pixel_sigma: float = 0.1) -> Array:
        """The stereo rig's own first-order covariances (N, 3, 3) of triangulated points (mm²):
        ``σ_px² (JᵀJ)⁻¹`` with ``J`` the projection Jacobian into both images
        (:func:`calib_core.vision.triangulate.projection_jacobian`); ``camera`` defaults to the
        simulator's rig."""
        from ..vision.camera import default_stereo_camera
        from ..vision.triangulate import projection_jacobian

        J = projection_jacobian(camera or default_stereo_camera(), np.asarray(points_camera, dtype=float))
        return pixel_sigma**2 * np.linalg.inv(np.swapaxes(J, 1, 2) @ J)

    def noisy(self, points_camera: Array, covariances: Array, rng: np.random.Generator, size=()) -> Array:
        """Points (size..., N, 3) drawn from N(points, covariances)."""
        L = np.linalg.cholesky(covariances)
        z = rng.standard_normal(tuple(np.atleast_1d(size)) + points_camera.shape if size != () else points_camera.shape)
        return points_camera + np.einsum("nij,...nj->...ni", L, z)
