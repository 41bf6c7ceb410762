"""One exception hierarchy for the calibration core.

Every error that a user can cause (a bad file, an unreachable joint value, a pose set that
does not determine the parameters) is a :class:`HybridCalError`; the CLI maps each class to
one line on stderr and an exit code, the service to an HTTP status. Anything else escaping the
core is a bug.
"""

from __future__ import annotations


class HybridCalError(Exception):
    """Base class of every error the core raises on purpose."""

    exit_code = 1


class InputError(HybridCalError):
    """A file or argument is malformed: unreadable, not JSON, missing keys, wrong shapes, NaN."""

    exit_code = 2


class ReachError(InputError):
    """A joint or slider value lies outside its limits, or the mechanism cannot assemble there."""


class IdentifiabilityError(HybridCalError):
    """The pose set does not determine the parameters (rank-deficient identification)."""

    exit_code = 3


class ConvergenceError(HybridCalError):
    """The solver did not reach a usable solution."""

    exit_code = 4


class OutOfReachError(ReachError):
    """A target the serial arm cannot reach at all (too far, too near, with the asked tool axis)."""


class JointLimitError(ReachError):
    """A target the arm reaches only with a joint outside its limits."""


class ApproachError(ReachError):
    """A position the arm reaches, but not with the asked tool axis (a 5-axis arm cannot point anywhere)."""
