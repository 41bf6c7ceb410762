"""Identification of ``T_a`` and ``T_b`` (seed §4.3): :func:`calibrate` and its :class:`IdentificationResult`.

Methods (``method=``):

- ``points-ml`` (default): maximum likelihood on every chessboard corner, see :mod:`.points_ml`.
- ``paper``: the seed's LM on ``log(T_m T_c⁻¹)``, see :mod:`.paper`.

Both start from the better (lower cost) of the file's nominal and a closed-form robot-world/
hand-eye solution (:mod:`.initial`), so the nominal is optional and one wrong by a half turn still
converges; ``init="nominal"`` reproduces the seed's start exactly.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.special import gammaincinv

from .. import se3
from ..errors import ConvergenceError, HybridCalError, IdentifiabilityError, InputError
from ..formats import RESULT_FORMAT, MeasurementSet
from ..se3 import Array
from .halfturn import ambiguous_poses, resolve_half_turns
from .initial import robot_world_hand_eye
from .metrics import pose_errors, summarise
from .paper import error_twists, fit_paper
from .points_ml import ROBUST_LOSSES, Noise, fit_points_ml, point_residuals, pose_scores
from .problem import Problem, build_problem, check_motion
from .robot_noise import ROBOT_NOISE_MODES, fit_with_robot_noise

METHODS = ("points-ml", "paper")
INITS = ("best", "nominal", "closed-form")
OUTLIER_FLOOR = 4.0
"""Smallest ratio of a pose's mean squared corner residual to the median pose's that is flagged."""
FIT_RESIDUAL_LIMIT = 20.0
"""A solution whose median pose fits its corners this many times worse (RMS) than the per-pose
rigid fits do is not an answer (a local minimum, or the wrong robot): refused."""
CLOSED_FORM_POSES = 100
"""At most this many poses (evenly spread over the file) feed the closed-form starting point."""
RANK_TOLERANCE = 1e-6
"""Smallest accepted ratio of the equilibrated Jacobian's smallest to largest singular value."""


@dataclass
class IdentificationResult:
    """The outcome of :func:`calibrate`; :meth:`to_json` gives the contract's result file (§3)."""

    method: str
    T_a: Array
    T_b: Array
    covariance_xi: Array  # (12, 12) of (ξ_a, ξ_b), mm and rad
    singular_values: Array  # (12,) of the equilibrated identification Jacobian
    before: list[dict]
    after: list[dict]
    before_source: str
    initialisation: str
    iterations: int
    converged: bool
    solve_seconds: float
    noise: dict = field(default_factory=dict)
    outlier_poses: list[dict] = field(default_factory=list)
    n_poses: int = 0
    n_points: int = 0
    history: list[dict] = field(default_factory=list)  # the LM's accepted steps: iteration, cost, damping
    poses_reversed: list[int] = field(default_factory=list)  # ambiguous poses taken in reverse order (§7)

    @property
    def xi_a(self) -> Array:
        return se3.log_se3(self.T_a)

    @property
    def xi_b(self) -> Array:
        return se3.log_se3(self.T_b)

    @property
    def std(self) -> Array:
        """One-sigma std of (ξ_a, ξ_b), (12,)."""
        return np.sqrt(np.clip(np.diag(self.covariance_xi), 0, None))

    def to_json(self) -> dict:
        std = self.std
        sv = self.singular_values
        return {
            "format": RESULT_FORMAT,
            "method": self.method,
            "T_a": self.T_a.tolist(),
            "T_b": self.T_b.tolist(),
            "xi_a": self.xi_a.tolist(),
            "xi_b": self.xi_b.tolist(),
            "std": {"xi_a": std[:6].tolist(), "xi_b": std[6:].tolist()},
            "covariance_xi": self.covariance_xi.tolist(),
            "residuals": {"before": self.before, "after": self.after, "before_source": self.before_source},
            "summary": {"before": summarise(self.before), "after": summarise(self.after)},
            "identifiability": {
                "singular_values": sv.tolist(),
                "condition_number": float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf"),
            },
            "noise": self.noise,
            "outlier_poses": self.outlier_poses,
            "poses_reversed": self.poses_reversed,
            "initialisation": self.initialisation,
            "poses": self.n_poses,
            "points": self.n_points,
            "iterations": self.iterations,
            "converged": self.converged,
            "solve_seconds": self.solve_seconds,
            "convergence": self.history,
        }


def _equilibrated_singular_values(JtJ: Array) -> Array:
    """Singular values (descending) of ``J`` with unit-norm columns, from ``JᵀJ`` (12, 12).

    Unit-free, so mm and rad compare. Taken from the 12×12 normal matrix (not a 3K×12 SVD) for
    speed; that squares the condition number, which is fine at the refusal threshold below.
    """
    d = np.sqrt(np.diag(JtJ))
    d = np.where(d > 0, d, 1.0)
    eig = np.linalg.eigvalsh(JtJ / np.outer(d, d))
    return np.sqrt(np.clip(eig[::-1], 0, None))


def _check_rank(sv: Array) -> None:
    if sv[-1] <= RANK_TOLERANCE * sv[0]:
        raise IdentifiabilityError(
            "the poses do not determine all 12 parameters (the identification Jacobian is rank-"
            f"deficient, condition number {sv[0] / max(sv[-1], 1e-300):.1e}): add poses that rotate "
            "the flange about different axes and spread over the workspace"
        )


def _xi_covariance(T_a: Array, T_b: Array, cov_delta: Array) -> Array:
    """Covariance of ``(ξ_a, ξ_b)`` from that of left perturbations ``(δ_a, δ_b)``.

    ``exp(δ^) exp(ξ^) = exp((ξ + A(ξ)⁻¹ δ)^)`` to first order, with ``A`` the seed's Eq. (8).
    """
    A_inv = np.linalg.inv(se3.left_jacobian_se3(se3.log_se3(np.stack([T_a, T_b]))))  # (2, 6, 6)
    M = np.zeros((12, 12))
    M[:6, :6], M[6:, 6:] = A_inv
    return M @ cov_delta @ M.T


def _flag_outlier_poses(prob: Problem, T_a: Array, T_b: Array, noise: Noise | None) -> list[dict]:
    """Poses whose corners fit much worse than the rest: flagged, never dropped.

    Whether a pose disagrees with the others is a property of the data, not of the estimator, so
    the residuals come from a Huber-robust ``points-ml`` fit started at the method's solution
    (robust, so that the bad pose does not drag the fit and hide itself; ``points-ml`` so that the
    paper method's own bias does not spread clean poses' residuals).

    Statistic per pose: mean squared corner residual relative to the median pose's, which under
    the noise model is ≈ χ²_{3n}/(3n); flag above its 1 − 1e-4 quantile and at least 4× (twice
    the RMS), so that the bias of a less efficient estimator does not flag good poses.
    """
    robust = fit_points_ml(prob, T_a, T_b, noise=noise, loss="huber")
    r = point_residuals(prob, robust.T_a, robust.T_b)
    per_point = np.sum(r**2, axis=1)
    per_pose = np.bincount(prob.pose_of, weights=per_point, minlength=prob.n_poses) / np.maximum(
        prob.points_per_pose, 1
    )
    ref = np.median(per_pose)
    if ref <= 0:
        return []
    dof = 3 * np.maximum(prob.points_per_pose, 1)
    limit = np.maximum(2 * gammaincinv(dof / 2, 1 - 1e-4) / dof, OUTLIER_FLOOR)  # χ² quantile
    return [
        {"pose": int(i), "rms_mm": float(np.sqrt(per_pose[i])), "ratio_to_median": float(per_pose[i] / ref)}
        for i in np.flatnonzero(per_pose / ref > limit)
    ]


def _check_fit_explains_data(prob: Problem, T_a: Array, T_b: Array) -> None:
    """Raise :class:`ConvergenceError` if the solution leaves residuals far above the camera's noise.

    The yardstick is model-free: each pose's own rigid fit of the chessboard (``T_m``) shows how
    well corners can be fitted at all. Medians over poses, so a few outlier poses do not trigger it.
    """
    fit_res = prob.fit_residuals
    model_res = point_residuals(prob, T_a, T_b)
    per_pose = lambda r: np.bincount(prob.pose_of, np.sum(r**2, axis=1), prob.n_poses) / prob.points_per_pose  # noqa: E731
    real_poses = np.bincount(prob.pose_of, ~prob.virtual, prob.n_poses) > 0
    misfit = np.sqrt(np.median(per_pose(model_res)))
    if real_poses.any():
        noise = np.sqrt(np.median(per_pose(fit_res)[real_poses]))
        floor = 1e-3  # mm: noise-free data fit to rounding, which must not make any misfit "large"
    else:  # only given poses: no model-free yardstick; 0.25 mm is a generous stereo corner noise
        noise, floor = 0.0, 0.25
    if misfit > FIT_RESIDUAL_LIMIT * max(noise, floor):
        raise ConvergenceError(
            f"the solution does not explain the measurements (median corner residual {misfit:.3g} mm, "
            f"{misfit / max(noise, floor):.0f}× what the chessboard fits show): the solver stopped in a "
            "local minimum or the robot description is wrong; try --init best or check the nominal"
        )


def _use_robot_noise(ms: MeasurementSet, prob: Problem, mode: str, robust: str | None) -> bool:
    """Whether points-ml takes the robot's pose error as a noise term (:mod:`.robot_noise`)."""
    flange = bool(ms.poses) and ms.poses[0].is_flange_pose
    if mode == "off" or (mode == "auto" and not flange):
        return False
    reason = None
    if prob.virtual.any():
        reason = (
            "poses given as T_camera_platform carry no corners, so the camera's and the robot's errors "
            "cannot be told apart"
        )
    elif robust is not None:
        reason = "a robust loss is not combined with it"
    if reason is None:
        return True
    if mode == "on":
        raise InputError(f"the robot-noise term cannot be used here: {reason} (use robot noise 'off')")
    return False


def _start_cost(method: str, prob: Problem, T_a: Array, T_b: Array) -> float:
    if method == "paper":
        return float(np.sum(error_twists(prob, se3.log_se3(T_a), se3.log_se3(T_b)) ** 2))
    return float(np.sum(point_residuals(prob, T_a, T_b) ** 2))


def calibrate(
    ms: MeasurementSet,
    *,
    method: str = "points-ml",
    init: str = "best",
    robust: str | None = None,
    robot_noise: str = "auto",
    on_iteration: Callable[[dict], None] | None = None,
) -> IdentificationResult:
    """Identify ``T_a`` (serial base in camera) and ``T_b`` (parallel base on flange).

    Raises :class:`InputError` for unknown options, :class:`IdentifiabilityError` for pose sets
    that do not determine the parameters (with the missing motion named), and
    :class:`ConvergenceError` if the solver fails. ``on_iteration`` receives each LM step
    (``{"iteration", "cost", "damping"}``, iteration 0 the start) as it is taken.

    ``robot_noise`` (points-ml): estimate the robot's own pose error as a noise term
    (:mod:`.robot_noise`) — ``auto`` for flange poses (contract §8), ``on`` for joint poses too,
    ``off`` never.
    Poses flagged ``half_turn_ambiguous`` (contract §7) are resolved from the others and the
    kinematics (:mod:`.halfturn`); the result's ``poses_reversed`` lists those taken in reverse.
    A solution that explains nothing but would with the corners mirrored is refused as a board
    printed on the other face (``pattern.printed_face``).
    """
    _check_options(ms, method=method, init=init, robust=robust, robot_noise=robot_noise)
    options = {"method": method, "init": init, "robust": robust, "robot_noise": robot_noise}
    try:
        return _calibrate_resolving(ms, on_iteration=on_iteration, **options)
    except ConvergenceError:
        if not _mirrored_face_explains(ms, **options):
            raise
        raise InputError(
            "the corners are mirrored relative to the pattern (they fit the kinematics only with every "
            "pose's rows or columns reversed): they were measured with the wrong printed face; measure "
            "again with the face the board is printed on (hybridcal measure/remeasure --printed-face -z|+z; "
            f"this file's pattern.printed_face is '{ms.robot.printed_face}')"
        ) from None


def _calibrate_resolving(ms: MeasurementSet, *, on_iteration=None, **options) -> IdentificationResult:
    """:func:`_calibrate_ordered`, after resolving the ambiguous half turns (if any)."""
    if not ambiguous_poses(ms):
        return _calibrate_ordered(ms, on_iteration=on_iteration, **options)
    result, resolved, flipped = resolve_half_turns(ms, lambda m: _calibrate_ordered(m, **options))
    if on_iteration is not None:  # stream the final solve's steps (the trial solves stay quiet)
        result = _calibrate_ordered(resolved, on_iteration=on_iteration, **options)
    result.poses_reversed = flipped
    return result


def _mirrored_face_explains(ms: MeasurementSet, **options) -> bool:
    """Whether the data fit with every pose's corners mirrored (columns or rows reversed): the
    signature of a board measured with the wrong ``printed_face``."""
    rows, cols = ms.robot.pattern_rows, ms.robot.pattern_cols
    if (
        rows is None
        or cols is None
        or any(p.points_camera is None or not p.ordered or p.ids is not None for p in ms.poses)
    ):
        return False
    grid = np.arange(rows * cols).reshape(rows, cols)
    for perm in (grid[:, ::-1].ravel(), grid[::-1, :].ravel()):
        poses = tuple(
            replace(
                p,
                points_camera=p.points_camera[perm],
                points_covariance=None if p.points_covariance is None else p.points_covariance[perm],
            )
            for p in ms.poses
        )
        try:
            _calibrate_resolving(replace(ms, poses=poses), **options)
        except HybridCalError:
            continue
        return True
    return False


def _check_options(ms: MeasurementSet, *, method: str, init: str, robust: str | None, robot_noise: str) -> None:
    if method not in METHODS:
        raise InputError(f"unknown method {method!r}: choose one of {', '.join(METHODS)}")
    if init not in INITS:
        raise InputError(f"unknown init {init!r}: choose one of {', '.join(INITS)}")
    if robust is not None and robust not in ROBUST_LOSSES:
        raise InputError(f"unknown robust loss {robust!r}: choose one of {', '.join(ROBUST_LOSSES)}")
    if robust is not None and method != "points-ml":
        raise InputError("a robust loss applies to the points-ml method only")
    if robot_noise not in ROBOT_NOISE_MODES:
        raise InputError(f"unknown robot noise mode {robot_noise!r}: choose one of {', '.join(ROBOT_NOISE_MODES)}")
    if init == "nominal" and ms.nominal is None:
        raise InputError("init 'nominal' needs a nominal T_a, T_b in the measurement file")


def _calibrate_ordered(
    ms: MeasurementSet,
    *,
    method: str = "points-ml",
    init: str = "best",
    robust: str | None = None,
    robot_noise: str = "auto",
    on_iteration: Callable[[dict], None] | None = None,
) -> IdentificationResult:
    """:func:`calibrate` of a set without ambiguous half turns (options already checked)."""
    t0 = time.perf_counter()
    prob = build_problem(ms)
    check_motion(prob.G)

    # Starting point: nominal, closed form, or the better of the two.
    candidates: list[tuple[str, Array, Array]] = []
    if init in ("best", "closed-form"):
        # A starting point needs no more than ~100 poses; more only cost OpenCV time (linear).
        pick = np.unique(np.linspace(0, prob.n_poses - 1, min(prob.n_poses, CLOSED_FORM_POSES)).round().astype(int))
        candidates.append(("closed-form", *robot_world_hand_eye(prob.parallel_base_measured[pick], prob.G[pick])))
    if init in ("best", "nominal") and ms.nominal is not None:
        candidates.append(("nominal", *ms.nominal))
    costs = [_start_cost(method, prob, Ta, Tb) for _, Ta, Tb in candidates]
    init_name, T_a0, T_b0 = candidates[int(np.argmin(costs))]
    if prob.unordered.any() and ms.nominal is not None:
        # Unordered poses were matched with the nominal's prediction; match again with the start.
        prob = build_problem(ms, prior=(T_a0, T_b0))

    file_noise = None if ms.noise is None else Noise(ms.noise.lateral_mm, ms.noise.depth_mm, "file")
    robot_fit = None
    if method == "points-ml" and _use_robot_noise(ms, prob, robot_noise, robust):
        camera_fit = fit_points_ml(prob, T_a0, T_b0, noise=file_noise)
        robot_fit = fit_with_robot_noise(prob, camera_fit, on_iteration=on_iteration)
        fit = robot_fit.fit
        JtJ = fit.normal_matrix
        sv = _equilibrated_singular_values(JtJ)
        _check_rank(sv)
        cov_xi = _xi_covariance(fit.T_a, fit.T_b, np.linalg.inv(JtJ))
        noise_json = robot_fit.noise_json()
        T_a, T_b, iterations, converged, history = fit.T_a, fit.T_b, fit.iterations, fit.converged, fit.history
    elif method == "points-ml":
        fit = fit_points_ml(prob, T_a0, T_b0, noise=file_noise, loss=robust, on_iteration=on_iteration)
        JtJ = fit.normal_matrix
        sv = _equilibrated_singular_values(JtJ)
        _check_rank(sv)
        cov_delta = np.linalg.inv(JtJ)
        if prob.virtual.any():
            # Corners made from a given pose are not independent observations (one pose error
            # moves them all): cluster the covariance by pose (sandwich), as for the paper method.
            scores = pose_scores(prob, fit)
            P = prob.n_poses
            cov_delta = cov_delta @ (scores.T @ scores) @ cov_delta * P / max(P - 2, 1)
        noise_json = {"model": "ray", "source": fit.noise.source}
        if fit.noise.source != "covariances":
            noise_json |= {"lateral_mm": fit.noise.lateral_mm, "depth_mm": fit.noise.depth_mm}
        cov_xi = _xi_covariance(fit.T_a, fit.T_b, cov_delta)
        T_a, T_b, iterations, converged, history = fit.T_a, fit.T_b, fit.iterations, fit.converged, fit.history
    else:
        pfit = fit_paper(prob, T_a0, T_b0, on_iteration=on_iteration)
        J = pfit.jacobian
        JtJ = J.T @ J
        sv = _equilibrated_singular_values(JtJ)
        _check_rank(sv)
        # Sandwich covariance: the unweighted LS estimator with the error twists' own 6×6
        # covariance (estimated from the residuals), so the std is honest about mixed units.
        P = prob.n_poses
        S = pfit.residuals.T @ pfit.residuals / max(P - 2, 1)
        JtJ_inv = np.linalg.inv(JtJ)
        Jp = J.reshape(P, 6, 12)
        meat = np.einsum("pia,ij,pjb->ab", Jp, S, Jp)
        cov_xi = JtJ_inv @ meat @ JtJ_inv  # already in (ξ₁, ξ₂) coordinates
        T_a, T_b, iterations, converged = pfit.T_a, pfit.T_b, pfit.iterations, pfit.converged
        history = pfit.history
        noise_json = {"model": "pose-twist", "source": "estimated", "twist_covariance": S.tolist()}
    if robot_fit is None:
        _check_fit_explains_data(prob, T_a, T_b)
    else:
        robot_fit.check_plausible()
    solve_seconds = time.perf_counter() - t0

    if not (np.all(np.isfinite(T_a)) and np.all(np.isfinite(T_b))):
        raise ConvergenceError("the solver diverged (non-finite parameters)")

    F_par = se3.translation(prob.P_platform)
    if ms.nominal is not None:
        before_source, T_a_bef, T_b_bef = "nominal", *ms.nominal
    else:
        before_source, T_a_bef, T_b_bef = init_name, T_a0, T_b0
    before = pose_errors(T_a_bef @ prob.G @ T_b_bef @ F_par, prob.T_measured)
    after = pose_errors(T_a @ prob.G @ T_b @ F_par, prob.T_measured)
    if robot_fit is None:
        outliers = _flag_outlier_poses(prob, T_a, T_b, file_noise)
    else:
        outliers = robot_fit.outlier_poses()
    return IdentificationResult(
        method=method,
        T_a=T_a,
        T_b=T_b,
        covariance_xi=cov_xi,
        singular_values=sv,
        before=before,
        after=after,
        before_source=before_source,
        initialisation=init_name,
        iterations=iterations,
        converged=converged,
        solve_seconds=solve_seconds,
        history=history,
        noise=noise_json,
        outlier_poses=outliers,
        n_poses=prob.n_poses,
        n_points=len(prob.y),
    )
