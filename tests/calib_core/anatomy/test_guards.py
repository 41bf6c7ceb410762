"""Guards: refused inputs (one clear line) and warned-about configurations."""

from __future__ import annotations

import numpy as np
import pytest

from calib_core import se3
from calib_core.anatomy import guards
from calib_core.anatomy.paired import transform_points
from calib_core.anatomy.register import register
from calib_core.errors import InputError

T = se3.make_transform(se3.exp_so3([0.2, 0.4, -0.3]), [10.0, -20.0, 750.0])
X = np.array([[0.0, 0, 0], [50, 5, 0], [10, 40, 8], [-20, 15, 30], [30, -25, 12]])


@pytest.mark.parametrize(
    ("model", "measured", "message"),
    [
        (X[:2], transform_points(T, X[:2]), "at least 3"),
        (X, transform_points(T, X[:4]), "fiducials pair by index"),
        (np.array([[0.0, 0, 0], [10, 0, 0], [20, 0, 0], [30, 0.1, 0]]), None, "collinear"),
        (np.zeros((4, 3)), None, "coincide"),
        (np.vstack([X[:4], [[np.nan, 0, 0]]]), transform_points(T, X), "non-finite"),
        (X, np.vstack([transform_points(T, X[:4]), [[np.inf, 0, 0]]]), "non-finite"),
    ],
)
def test_refused_with_one_line(model, measured, message):
    if measured is None:
        measured = transform_points(T, np.nan_to_num(model))
    with pytest.raises(InputError, match=message) as info:
        register(model, measured)
    assert "\n" not in str(info.value)


def test_thresholds_of_collinearity():
    line = np.array([[0.0, 0, 0], [30, 0, 0], [60, 0, 0], [90, 0, 0]])
    slightly = line + [[0, 0, 0], [0, 4, 0], [0, -4, 0], [0, 0, 0]]  # off-line spread ~6 %
    assert guards.COLLINEAR_BELOW < guards.collinearity(slightly) < guards.NEARLY_COLLINEAR_BELOW
    assert any("nearly collinear" in w for w in guards.check_configuration(slightly))
    with pytest.raises(InputError, match="collinear"):
        guards.check_configuration(line + [[0, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 0]])  # ~1.5 %
    assert guards.check_configuration(X) == []


def test_symmetric_configuration_is_warned_about():
    # A square: relabelling by a quarter turn fits exactly as well, so a swap is undetectable.
    square = np.array([[0.0, 0, 0], [40, 0, 0], [40, 40, 0], [0, 40, 0]])
    rng = np.random.default_rng(1)
    Y = transform_points(T, square) + rng.normal(scale=0.1, size=(4, 3))
    reg = register(square, Y, fle_mm=0.25)
    assert any("symmetric" in w for w in reg.warnings)
    assert guards.symmetric_relabellings(square, 0.5)  # the rotations of the square
    # An irregular set has no relabelling that keeps its distances.
    assert guards.symmetric_relabellings(X, 0.75) == []
    assert not any("symmetric" in w for w in register(X, transform_points(T, X), fle_mm=0.25).warnings)


def test_isosceles_triangle_swap_is_warned_about():
    tri = np.array([[0.0, 0, 0], [60, 0, 0], [30, 45, 0]])  # vertex 2 on the symmetry axis
    reg = register(tri, transform_points(T, tri), fle_mm=0.25)
    assert any("symmetric" in w and "0→1" in w for w in reg.warnings)


def test_hull_status():
    cube = np.array([[x, y, z] for x in (0, 40) for y in (0, 40) for z in (0, 40)], float)
    inside = guards.hull_status(cube, [[20, 20, 20], [100, 20, 20], [39, 1, 1]])
    assert inside.tolist() == [True, False, True]


def test_few_fiducials_warn_that_the_fle_estimate_is_rough():
    reg = register(X[:4], transform_points(T, X[:4]) + 0.1)
    assert reg.fle_source == "fre" and any("only 4 fiducials" in w for w in reg.warnings)


def test_relabelling_search_is_bounded():
    # A tolerance as large as the set admits all 10! relabellings: the search stops at its limit.
    pts = np.random.default_rng(2).normal(size=(10, 3)) * 30.0
    assert len(guards.symmetric_relabellings(pts, 1e3, limit=50)) == 50
    assert guards.symmetric_relabellings(np.zeros((11, 3)), 1.0) == []  # beyond SYMMETRY_MAX_N: not searched
