"""Registration of the patient's anatomy end to end (contract §9): fiducials, guards, the
optional surface refinement, predicted TRE at the targets, and the result file.

The FLE used for the prediction, in this order: the per-point covariances of the measured
fiducials (the stereo camera's own, anisotropic: weighted registration, TRE by first-order
propagation), else the FLE given (``--fle-mm``), else the FLE estimated from the FRE. With a
surface refinement the prediction comes from the point-to-plane fit's own covariance (noise of
the digitised points only: the mesh's segmentation error is not in it).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from ..errors import InputError
from ..se3 import Array
from . import guards
from .mesh import SurfaceIndex
from .paired import (
    common_error_pose_covariance,
    fre,
    mirror_check,
    register_paired,
    register_weighted,
    residuals,
    transform_points,
    unweighted_pose_covariance,
)
from .surface import SurfaceFit, refine_surface
from .tre import fitzpatrick_tre, fle_from_fre, principal_axes, rms_from_covariance, target_covariance, tre_growth

RESULT_FORMAT = "hybrid-registration-result/1"
MIN_SURFACE_POINTS = 6
FEW_FOR_FLE = 6
"""Below this many fiducials an FLE estimated from the FRE rests on few degrees of freedom (3N − 6)."""
CHI2_WARN = 3.0
"""Weighted fit: χ²/(3N − 6) above this says the covariances are too small for the residuals."""


@dataclass(frozen=True)
class TargetTRE:
    """Predicted registration error at one target."""

    point_model: Array  # (3,)
    point_camera: Array  # (3,) at the registration
    rms_mm: float
    covariance: Array  # (3, 3) mm², camera frame
    inside_hull: bool
    growth: float  # eq. 46's 1 + ⅓ Σ d_k²/f_k² (⟨TRE²⟩ relative to the centroid's)

    def to_json(self) -> dict:
        return {
            "point_model": self.point_model.tolist(),
            "point_camera": self.point_camera.tolist(),
            "rms_mm": self.rms_mm,
            "covariance_mm2": self.covariance.tolist(),
            "inside_fiducial_hull": self.inside_hull,
            "tre_growth": self.growth,
        }


@dataclass(frozen=True)
class Registration:
    """Outcome of :func:`register`."""

    method: str  # "paired" | "paired+surface"
    T_camera_model: Array  # (4, 4)
    residuals_mm: Array  # (N,) per fiducial, at T_camera_model
    fle_mm: float  # 3-D RMS FLE used for the prediction
    fle_source: str  # "given" | "fre" | "covariance"
    weighted: bool
    targets: dict[str, TargetTRE]
    paired_T: Array  # (4, 4) the paired-point result (the seed of the surface refinement)
    paired_residuals_mm: Array  # (N,)
    surface: SurfaceFit | None = None
    chi2: float | None = None  # weighted fit only
    names: list[str] | None = None
    warnings: list[str] = field(default_factory=list)

    @property
    def fre_mm(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_mm**2)))

    def to_json(self) -> dict:
        out: dict = {
            "format": RESULT_FORMAT,
            "method": self.method,
            "T_camera_model": self.T_camera_model.tolist(),
            "fre_mm": self.fre_mm,
            "residuals_mm": self.residuals_mm.tolist(),
            "fle_mm": self.fle_mm,
            "predicted_tre_mm": {name: t.rms_mm for name, t in self.targets.items()},
            "n_fiducials": len(self.residuals_mm),
        }
        if self.surface is not None:
            out["surface"] = self.surface.to_json()
        out["fle_source"] = self.fle_source
        out["weighted"] = self.weighted
        if self.names is not None:
            out["fiducial_names"] = list(self.names)
        out["targets"] = {name: t.to_json() for name, t in self.targets.items()}
        paired_fre = float(np.sqrt(np.mean(self.paired_residuals_mm**2)))
        out["paired"] = {
            "T_camera_model": self.paired_T.tolist(),
            "fre_mm": paired_fre,
            "residuals_mm": self.paired_residuals_mm.tolist(),
        }
        if self.chi2 is not None:
            out["paired"]["chi2"] = self.chi2
        out["warnings"] = list(self.warnings)
        return out


def check_covariances(C: ArrayLike, n: int, where: str = "covariances") -> Array:
    """(N, 3, 3) symmetric positive-definite finite covariances (mm²), or :class:`InputError`."""
    try:
        C = np.asarray(C, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{where}: expected {n} 3×3 matrices (mm²)") from None
    if C.shape != (n, 3, 3):
        raise InputError(f"{where}: expected shape {n}x3x3 (one 3×3 covariance per point), got {C.shape}")
    if not np.all(np.isfinite(C)):
        raise InputError(f"{where}: contains a non-finite value (NaN or infinity)")
    if not np.allclose(C, np.swapaxes(C, 1, 2), rtol=1e-6, atol=1e-12 * max(1.0, float(np.abs(C).max()))):
        raise InputError(f"{where}: every 3×3 covariance must be symmetric")
    if np.any(np.linalg.eigvalsh(C) <= 0):
        raise InputError(f"{where}: every 3×3 covariance must be positive definite")
    return C


def register(
    model_fiducials: ArrayLike,
    measured_fiducials: ArrayLike,
    *,
    covariances: ArrayLike | None = None,
    fle_mm: float | None = None,
    targets: dict[str, ArrayLike] | None = None,
    mesh=None,
    surface_points: ArrayLike | None = None,
    names: list[str] | None = None,
    trim: float = 0.15,
    spread_deg: float = 10.0,
    common_error: tuple[ArrayLike, ArrayLike] | None = None,
) -> Registration:
    """Register the anatomy: ``T_camera_model`` from fiducials paired by index, refined on the bone
    surface when ``mesh`` (a ``trimesh.Trimesh`` or a :class:`SurfaceIndex`, model frame) and
    ``surface_points`` (M, 3, camera frame) are given.

    ``model_fiducials`` (N, 3) model frame, ``measured_fiducials`` (N, 3) camera frame, mm;
    ``covariances`` (N, 3, 3) the measured points' (mm², camera frame) for the weighted fit;
    ``fle_mm`` the 3-D RMS FLE if known; ``targets`` named model-frame points for the predicted
    TRE. ``common_error`` ``(rotations (N, 3, 3), Σ_δ (3, 3))``: an error the measured fiducials
    share, ``y_i += R_i δ`` (a tracked pointer's tip offset:
    :func:`.paired.common_error_pose_covariance`), added to the paired prediction; ``covariances``
    are then the per-point part only. Raises :class:`InputError` for < 3 fiducials, unequal
    counts, non-finite values, collinear fiducials, fewer than 6 surface points or a mesh without
    the points.
    """
    X, Y = guards.check_pairs(model_fiducials, measured_fiducials)
    n = len(X)
    warnings = guards.check_configuration(X, "model fiducials")
    guards.check_configuration(Y, "measured fiducials")
    if fle_mm is not None and not (np.isfinite(fle_mm) and fle_mm > 0):
        raise InputError(f"--fle-mm must be a positive number, got {fle_mm}")
    if (mesh is None) != (surface_points is None):
        raise InputError("a surface refinement needs both the mesh and the surface points")
    if names is not None and len(names) != n:
        raise InputError(f"{len(names)} fiducial names for {n} fiducials")
    tgt = {}
    for name, p in (targets or {}).items():
        tgt[str(name)] = guards.check_points([p], f"target {name}", minimum=1)[0]

    # Paired-point fit.
    chi2 = None
    if covariances is not None:
        C = check_covariances(covariances, n)
        fit = register_weighted(X, Y, C)
        T_paired, pose_cov, chi2 = fit.T, fit.covariance, float(fit.chi2)
        fle_used, fle_source = float(np.sqrt(np.mean(np.trace(C, axis1=1, axis2=2)))), "covariance"
        if fle_mm is not None:
            warnings.append("--fle-mm is not used: the measured fiducials carry their own covariances")
        if n > 2 and chi2 / (3 * n - 6) > CHI2_WARN:
            warnings.append(
                f"the residuals are larger than the covariances predict (χ²/(3N−6) = {chi2 / (3 * n - 6):.1f}): "
                "a fiducial may be mislocalised, or the covariances are too small"
            )
    else:
        T_paired = register_paired(X, Y)
        f = float(fre(T_paired, X, Y))
        if fle_mm is not None:
            fle_used, fle_source = float(fle_mm), "given"
        else:
            fle_used, fle_source = fle_from_fre(f, n), "fre"
            if n < FEW_FOR_FLE:
                warnings.append(
                    f"the FLE is estimated from the FRE of only {n} fiducials ({3 * n - 6} degrees of freedom): "
                    "the predicted TRE is rough; give the FLE (--fle-mm) if it is known"
                )
        pose_cov = None  # isotropic: eq. 46 below (and its covariance form)
    mc = mirror_check(X, Y)
    if mc.mirrored:
        warnings.append(
            f"the measured fiducials fit the model's mirror image better (FRE {mc.fre_reflection_mm:.2f} mm against "
            f"{mc.fre_rotation_mm:.2f} mm for the best rotation): left and right swapped, or a mirrored model? "
            "The result is the best rotation, not a reflection"
        )
    if common_error is not None:
        R, S_delta = _check_common_error(common_error, n)
        if pose_cov is None:  # the covariance form of eq. 46, to which the shared term adds
            iso = np.broadcast_to((fle_used**2 / 3) * np.eye(3), (n, 3, 3))
            pose_cov = unweighted_pose_covariance(T_paired, X, iso)
        pose_cov = pose_cov + common_error_pose_covariance(
            T_paired,
            X,
            R,
            S_delta,
            None if covariances is None else C,  # C: checked above
        )
    warnings += guards.symmetry_warnings(X, Y, fle_used)
    res_paired = residuals(T_paired, X, Y)

    # Surface refinement.
    surface = None
    T = T_paired
    if mesh is not None:
        S = guards.check_points(surface_points, "surface points", minimum=MIN_SURFACE_POINTS)
        index = mesh if isinstance(mesh, SurfaceIndex) else SurfaceIndex(mesh)
        surface = refine_surface(index, S, T_paired, trim=trim, spread_deg=spread_deg)
        T = surface.T
        if common_error is not None and surface.covariance is not None:
            warnings.append(
                "the predicted TRE is the surface fit's: it leaves out the error the digitised points share "
                "(the pointer's tip offset), which moves the surface points alike"
            )
        if surface.covariance is None:
            warnings.append(
                "the surface points do not determine the pose (the fit can slide along the surface): "
                "digitise points on differently oriented faces of the bone; the predicted TRE is the fiducials'"
            )

    # Predicted TRE at the targets.
    out_targets: dict[str, TargetTRE] = {}
    if tgt:
        P = np.array(list(tgt.values()))
        inside = guards.hull_status(X, P)
        growth = tre_growth(X, P)
        if surface is not None and surface.covariance is not None:
            covs = target_covariance(T, surface.covariance, P)
        elif pose_cov is not None:
            covs = target_covariance(T, pose_cov, P)
        else:
            covs = _isotropic_target_covariances(T, X, P, fle_used)
        rms = rms_from_covariance(covs)
        if surface is None and pose_cov is None:
            rms = fitzpatrick_tre(X, P, fle_used)  # eq. 46 (equal to √tr of the covariance form)
        cam = transform_points(T, P)
        for k, name in enumerate(tgt):
            out_targets[name] = TargetTRE(P[k], cam[k], float(rms[k]), covs[k], bool(inside[k]), float(growth[k]))
            if not inside[k] and growth[k] > guards.FAR_TARGET_GROWTH and surface is None:
                pa = principal_axes(X)
                dist = float(np.linalg.norm(P[k] - pa.centroid))
                warnings.append(
                    f"target {name} is far outside the fiducials ({dist:.0f} mm from their centroid, RMS TRE "
                    f"{np.sqrt(growth[k]):.1f}× that at the centroid): TRE grows there, add fiducials around it"
                )
    return Registration(
        method="paired" if surface is None else "paired+surface",
        T_camera_model=T,
        residuals_mm=residuals(T, X, Y),
        fle_mm=fle_used,
        fle_source=fle_source,
        weighted=covariances is not None,
        targets=out_targets,
        paired_T=T_paired,
        paired_residuals_mm=res_paired,
        surface=surface,
        chi2=chi2,
        names=names,
        warnings=warnings,
    )


def _check_common_error(common_error, n: int) -> tuple[Array, Array]:
    """``(rotations (N, 3, 3), Σ_δ (3, 3))`` checked, or :class:`InputError`."""
    try:
        R, S = (np.asarray(a, dtype=float) for a in common_error)
    except (TypeError, ValueError):
        raise InputError(
            "common error: expected the pointer's rotations (N×3×3) and its offset covariance (3×3)"
        ) from None
    if R.shape != (n, 3, 3) or not np.all(np.isfinite(R)):
        raise InputError(f"common error: expected {n} finite 3×3 rotations (one per fiducial), got shape {R.shape}")
    if not np.allclose(R @ np.swapaxes(R, 1, 2), np.eye(3), atol=1e-6) or np.any(np.linalg.det(R) <= 0):
        raise InputError("common error: every rotation must be a proper rotation matrix")
    return R, check_covariances(S[None], 1, "common error: the offset covariance")[0]


def _isotropic_target_covariances(T: Array, X: Array, P: Array, fle_mm: float) -> Array:
    """Target covariances (M, 3, 3) of the unweighted fit under isotropic FLE (σ² = FLE²/3)."""
    C = np.broadcast_to((fle_mm**2 / 3) * np.eye(3), (len(X), 3, 3))
    return target_covariance(T, unweighted_pose_covariance(T, X, C), P)
