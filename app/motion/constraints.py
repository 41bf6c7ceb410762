"""Forbidden regions enforced on the command: the velocity filter of every tick (issue 12).

Given the tool position ``p`` and the desired tool velocity ``v_d`` (camera frame, mm, mm/s), the
filter returns the velocity nearest ``v_d`` that

- approaches no region faster than a velocity damper allows (Faverjon & Tournassoud's damper,
  as in the dVRK's and MAKO's virtual fixtures): ``n_iᵀ v ≥ −η (d_i − d_safe)`` for each region
  ``i`` with signed distance ``d_i`` and outward normal ``n_i`` at the tool; motion along the
  boundary (``n_iᵀ v = 0``) and away from it stay free;
- keeps the triglide's sliders in their stroke this tick (its slider rates, a linear map of
  ``v``, bounded by the room left on each rail over ``dt``);
- keeps ``|v|`` within the speed limit (the supervisor's, which shrinks near regions),

by solving the small QP ``min |v − v_d|²`` subject to all of them at once, rather than clipping one
constraint after another (sequential clipping can undo an earlier clip and leave a region's
constraint violated where two regions or a region and the stroke meet).

Why it cannot enter a region. For a convex region the signed distance is a convex function of
the position, so it lies above its tangent plane: ``d(p + v dt) ≥ d(p) + n·v dt ≥ d(p) − η dt
(d(p) − d_safe)``. With ``η dt ≤ 1`` (checked), a tool at ``d ≥ d_safe`` stays at ``d ≥ d_safe``
after the step, whatever ``v_d``, by induction for ever. Non-convex meshes have no such bound, so
after the solve the step is checked against every near region's exact distance and shortened
(halved, down to a hold) if it would cross the margin: the guarantee then holds for them too, at
the cost of a less smooth slide along concave parts. Inside the margin (a goal can be anywhere, and
tele-surgical work sits close to tissue) the damper asks for a retreat of at most
``recover_mm_s``; when the constraints cannot all hold (wedged between regions, the stroke against
the retreat) the retreat is dropped to "no approach", and failing that the tool is held: a hold
never brings it closer to a convex region. The tool's power is enabled only outside the margin
(MAKO stops its reamer the same way).

The speed limit ``|v| ≤ s`` is a ball, not a polytope: the QP gets the box ``|v_k| ≤ s`` and then
tangent cuts ``uᵀv ≤ s`` at the solution's direction (a cutting-plane outer approximation that
converges to the ball's optimum in a few rounds); what remains above ``s`` is scaled down along
its direction, which keeps every constraint whose right-hand side is ≤ 0 (all of them outside the
margin; inside it the exact check above still applies).

Solver: quadprog (Goldfarb–Idnani dual active set, dense). For three variables and at most a
hundred-odd constraints it returns the exact optimum (not a tolerance-limited one as OSQP's ADMM
would: a constraint met to 1e-3 is not met), in microseconds, deterministically, with no warm
start or settings to tune, and says "infeasible" instead of returning a near-feasible point.

Regions far enough away cannot bind (``|v| ≤ s`` already keeps ``n·v ≥ −s ≥ −η (d − d_safe)`` for
``d ≥ d_safe + s/η``): only the near ones enter the QP, and a region whose bounding sphere
(:func:`bounding_sphere`, computed once) is already beyond that reach gets no exact distance query
at all (``|p − c| − R`` bounds its signed distance from below), so a scene's distant regions, even
meshes, cost one vectorised norm per tick. The geometry is :mod:`app.supervisor.regions`, used
here, not reimplemented.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import quadprog
from numpy.typing import ArrayLike

from app.supervisor.regions import Box, Capsule, Region, Sphere
from calib_core.errors import InputError
from calib_core.triglide import Triglide

Array = np.ndarray


@dataclass(frozen=True)
class ConstraintConfig:
    """The filter's parameters (mm, s)."""

    d_safe_mm: float = 10.0  # the margin kept from every region (the supervisor's exit margin)
    eta_per_s: float = 5.0  # damper gain: approach speed ≤ η · (distance beyond the margin)
    max_speed_mm_s: float = 50.0  # the hard cap; a call may ask for less (the supervisor's limit)
    recover_mm_s: float = 2.0  # inside the margin: the retreat asked for, at most
    check_tol_mm: float = 1e-6  # the exact step check's slack (float rounding of the distances)

    def __post_init__(self):
        if not (self.d_safe_mm >= 0 and self.eta_per_s > 0 and self.max_speed_mm_s > 0 and self.recover_mm_s >= 0):
            raise InputError("constraints need d_safe ≥ 0, η > 0, a positive speed cap and recover_mm_s ≥ 0")


@dataclass(frozen=True)
class RegionState:
    """One region at the tool: signed distance (mm, < 0 inside) and outward unit normal (3,)."""

    name: str
    distance_mm: float
    normal: Array


@dataclass(frozen=True)
class StrokeRate:
    """The triglide's stroke as bounds on this tick's velocity: ``lo ≤ A v ≤ hi`` (mm/s).

    ``A`` (3, 3) maps the tool's velocity (camera frame) to slider rates; ``lo``/``hi`` (3,) are
    the room left on each rail divided by ``dt`` (so ``lo ≤ 0 ≤ hi`` while in the stroke)."""

    A: Array
    lo: Array
    hi: Array


@dataclass(frozen=True)
class Filtered:
    """The filter's answer for one tick."""

    velocity: Array  # (3,) mm/s, camera frame: what to command
    status: str  # "free" (v = v_d), "constrained" (changed), "held" (no feasible motion: v = 0)
    active: tuple[str, ...]  # regions whose damper binds (the constraint the UI shows)
    stroke_limited: bool
    speed_limited: bool
    nearest: str | None  # the nearest region (None without regions)
    distance_mm: float  # its signed distance (exact within the dampers' reach, else a lower bound ≥ it)
    power_enabled: bool  # the tool's power: only outside the margin
    reason: str = ""


def region_state(region: Region, p: ArrayLike, distance: float | None = None) -> RegionState:
    """Signed distance and outward normal of ``region`` at ``p`` (3,), camera frame (``distance``:
    the region's distance at ``p`` when the caller has it already).

    The normal is ``(p − nearest_point(p)) / d`` (outward on both sides, as ``d`` changes sign);
    on the surface itself, where that is 0/0, a central difference of the distance."""
    p = np.asarray(p, dtype=float)
    d = float(region.distance(p)) if distance is None else float(distance)
    if abs(d) > 1e-9:
        n = (p - region.nearest_point(p)) / d
        norm = float(np.linalg.norm(n))
        if norm > 0.5:  # |p − nearest| = |d| by the geometry's contract: n is unit
            return RegionState(region.name, d, n / norm)
    h = 1e-4
    g = np.array([region.distance(p + h * e) - region.distance(p - h * e) for e in np.eye(3)]) / (2 * h)
    return RegionState(region.name, d, g / max(float(np.linalg.norm(g)), 1e-300))


def bounding_sphere(region: Region) -> tuple[Array, float]:
    """A sphere ``(centre (3,), radius)`` containing ``region`` (mm, camera frame): outside it,
    ``|p − centre| − radius`` is a lower bound of the region's signed distance."""
    if isinstance(region, Sphere):
        return np.asarray(region.centre, float), float(region.radius)
    if isinstance(region, Box):
        return np.asarray(region.centre, float), float(np.linalg.norm(region.half_extents))
    if isinstance(region, Capsule):
        a, b = np.asarray(region.a, float), np.asarray(region.b, float)
        return 0.5 * (a + b), 0.5 * float(np.linalg.norm(b - a)) + float(region.radius)
    V = np.asarray(region.vertices, float)
    c = 0.5 * (V.min(axis=0) + V.max(axis=0))
    return c, float(np.max(np.linalg.norm(V - c, axis=1)))


def stroke_rate(
    triglide: Triglide, q_parallel: ArrayLike, R_camera_parallelbase: ArrayLike, dt: float, *, margin_mm: float = 0.0
) -> StrokeRate:
    """The stroke's velocity bounds for a tick of ``dt`` s at slider values ``q_parallel`` (3,).

    The platform only translates, so the tool moves with it: ``v = R J ṗ`` with ``J = dP/dp``
    (:meth:`Triglide.jacobian`, parallel base frame) and ``R`` the parallel base's rotation in the
    camera frame, hence ``ṗ = (R J)⁻¹ v``. Linearised over the tick (the sliders' own controller
    clamps to the stroke; at a 2 ms tick the curvature's effect is far below a µm)."""
    p = np.asarray(q_parallel, dtype=float)
    lo, hi = triglide.stroke
    A = np.linalg.inv(np.asarray(R_camera_parallelbase, float) @ triglide.jacobian(p))
    return StrokeRate(A, (lo + margin_mm - p) / dt, (hi - margin_mm - p) / dt)


def _solve(v_d: Array, C: Array, b: Array) -> Array | None:
    """``argmin |v − v_d|²`` s.t. ``Cᵀ v ≥ b`` (quadprog's form), or None when infeasible."""
    try:
        return quadprog.solve_qp(np.eye(3), v_d, C, b, 0)[0]
    except ValueError:  # "constraints are inconsistent, no solution"
        return None


class VelocityFilter:
    """The regions and the filter's settings; :meth:`filter` once per tick (pure: no state)."""

    def __init__(self, regions: list[Region], config: ConstraintConfig | None = None):
        self.regions = list(regions)
        self.config = config or ConstraintConfig()
        # Bounding spheres, once: |p − c| − R is a lower bound of a region's signed distance, so a
        # region whose bound is beyond the dampers' reach needs no exact query this tick.
        spheres = [bounding_sphere(r) for r in self.regions]
        self._centres = np.array([c for c, _ in spheres]).reshape(-1, 3)
        self._radii = np.array([r for _, r in spheres])

    def project_goal(self, goal: ArrayLike, *, passes: int = 8) -> tuple[Array, bool]:
        """A goal (3,) within the margin of a region moved out to the margin along the region's
        normal; ``(goal', ok)``, ``ok`` False when overlapping regions keep pushing it back in
        (the velocity filter still keeps the tool out). Only regions whose bounding sphere comes
        within the margin of the goal are queried (the others cannot hold it)."""
        g = np.asarray(goal, dtype=float).copy()
        m = self.config.d_safe_mm
        near = lambda q: [  # noqa: E731 — regions whose lower bound is within the margin of q
            self.regions[i] for i in np.flatnonzero(np.linalg.norm(self._centres - q, axis=1) - self._radii < m)
        ]
        for _ in range(passes):
            moved = False
            for r in near(g):
                s = region_state(r, g)
                if s.distance_mm < m:
                    g = g + (m - s.distance_mm + 1e-6) * s.normal
                    moved = True
            if not moved:
                return g, True
        return g, all(r.distance(g) >= m for r in near(g))

    def filter(
        self,
        p: ArrayLike,
        v_desired: ArrayLike,
        dt: float,
        *,
        stroke: StrokeRate | None = None,
        speed_limit_mm_s: float | None = None,
    ) -> Filtered:
        """The commanded velocity (3,) for this tick from the desired one, tool at ``p`` (3,).

        ``dt``: the tick (s), ``η dt ≤ 1`` required (the damper's discrete-time guarantee).
        ``stroke``: the triglide's bounds (:func:`stroke_rate`); ``speed_limit_mm_s``: the
        supervisor's (capped by the config's)."""
        cfg = self.config
        p = np.asarray(p, dtype=float)
        v_d = np.asarray(v_desired, dtype=float)
        if not (dt > 0 and cfg.eta_per_s * dt <= 1 + 1e-12):
            raise InputError(f"the tick dt = {dt} s must be positive and at most 1/η = {1 / cfg.eta_per_s:g} s")
        s = cfg.max_speed_mm_s if speed_limit_mm_s is None else min(float(speed_limit_mm_s), cfg.max_speed_mm_s)
        s = max(s, 0.0)
        # Only regions that could bind: beyond d_safe + s/η, |v| ≤ s already keeps the damper.
        reach = cfg.d_safe_mm + s / cfg.eta_per_s + 1e-9
        # Exact distances where the bounding sphere's lower bound is within reach (or for the
        # nearest bound, so the nearest region is always named); normals for the near ones only.
        bounds = np.linalg.norm(self._centres - p, axis=1) - self._radii
        exact = bounds < reach
        if len(bounds):
            exact[int(np.argmin(bounds))] = True
        dists = np.where(exact, np.inf, bounds)  # the far ones keep their (≥ reach) lower bound
        for i in np.flatnonzero(exact):
            dists[i] = float(self.regions[i].distance(p))
        i_min = int(np.argmin(dists)) if len(dists) else -1
        dist = float(dists[i_min]) if len(dists) else float("inf")
        power = dist >= cfg.d_safe_mm - cfg.check_tol_mm
        near = [(self.regions[i], region_state(self.regions[i], p, dists[i])) for i in np.flatnonzero(dists < reach)]
        nearest_name = self.regions[i_min].name if len(dists) else None
        if not near and stroke is None:  # only the speed ball: its projection is a scaling
            speed = float(np.linalg.norm(v_d))
            v = v_d * (s / speed) if speed > s else v_d.copy()
            free = speed <= s
            return Filtered(
                velocity=v,
                status="free" if free else "constrained",
                active=(),
                stroke_limited=False,
                speed_limited=not free,
                nearest=nearest_name,
                distance_mm=dist,
                power_enabled=power,
            )
        rhs = np.array([-cfg.eta_per_s * (st.distance_mm - cfg.d_safe_mm) for _, st in near])
        rhs = np.minimum(rhs, min(cfg.recover_mm_s, 0.5 * s))  # inside the margin: a bounded retreat
        N = np.array([st.normal for _, st in near]).reshape(-1, 3)
        base_C = [N.T, np.eye(3), -np.eye(3)]  # dampers, the speed box
        base_b = [rhs, np.full(3, -s), np.full(3, -s)]
        if stroke is not None:
            base_C += [stroke.A.T, -stroke.A.T]
            base_b += [stroke.lo, -stroke.hi]
        reason = ""
        v = None
        for attempt in ("as asked", "no approach"):
            C, b = np.hstack(base_C), np.concatenate(base_b)
            v = _solve(v_d, C, b)
            # Tangent cuts of the speed ball at the solution's direction (a few rounds suffice).
            for _ in range(4):
                if v is None or np.linalg.norm(v) <= s * (1 + 1e-9):
                    break
                u = v / np.linalg.norm(v)
                C, b = np.hstack([C, -u[:, None]]), np.append(b, -s)
                v = _solve(v_d, C, b)
            if v is not None:
                break
            # Infeasible: keep "no approach" (≥ 0), drop the retreat, and try again.
            base_b[0] = np.minimum(rhs, 0.0)
            reason = "the retreat from inside the margin is blocked; approach only forbidden"
        if v is None:
            v = np.zeros(3)
            reason = "no motion meets every constraint: held"
        speed = float(np.linalg.norm(v))
        if speed > s:
            v = v * (s / speed)
        v = self._checked_step(p, v, dt, near)
        free = float(np.max(np.abs(v - v_d))) <= 1e-9 * max(1.0, s)
        held = not free and not np.any(v)
        if held and not reason:
            reason = "held at the margin"
        tol = 1e-6 * max(1.0, s)
        active = (
            () if free else tuple(st.name for (_, st), r in zip(near, rhs, strict=True) if st.normal @ v <= r + tol)
        )
        slider = stroke.A @ v if stroke is not None else None
        stroke_limited = (
            not free
            and slider is not None
            and bool(np.any(slider >= stroke.hi - tol) or np.any(slider <= stroke.lo + tol))
        )
        return Filtered(
            velocity=v,
            status="free" if free else ("held" if held else "constrained"),
            active=active,
            stroke_limited=stroke_limited,
            speed_limited=bool(np.linalg.norm(v_d) > s + 1e-9),
            nearest=nearest_name,
            distance_mm=dist,
            power_enabled=power,
            reason=reason,
        )

    def _checked_step(self, p: Array, v: Array, dt: float, near: list[tuple[Region, RegionState]]) -> Array:
        """``v`` shortened until the step ``p + v dt`` keeps the margin from every near region by
        their exact distances (a region already inside the margin: no closer than now). Convex
        regions pass at once (see the module docstring); concave meshes may need it."""
        if not near or not np.any(v):
            return v
        cfg = self.config
        # The floor is the margin (less the rounding slack), or where the tool is when already
        # deeper: never the current distance less the slack, which would let it creep in by the
        # slack every tick.
        regions = [(r, min(cfg.d_safe_mm - cfg.check_tol_mm, st.distance_mm)) for r, st in near]
        for _ in range(12):
            q = p + v * dt
            if all(r.distance(q) >= f for r, f in regions):
                return v
            v = 0.5 * v
        return np.zeros(3)
