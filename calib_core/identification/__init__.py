"""Identification of ``T_a`` and ``T_b`` (seed §4.3).

- :mod:`.calibrate`: the one entry point, :func:`calibrate` (methods, starting point, checks, the
  result file) and its :class:`IdentificationResult`.
- :mod:`.paper`: the seed's method, Eqs. (5)–(10) and Fig. 5's Levenberg–Marquardt.
- :mod:`.points_ml`: maximum likelihood on every chessboard corner (the default).
- :mod:`.problem`, :mod:`.initial`, :mod:`.metrics`, :mod:`.uncertainty`, :mod:`.design`: the
  per-pose data, the closed-form start, Eqs. (11)–(12), covariance propagation, pose design.
"""

from .calibrate import INITS, METHODS, IdentificationResult, calibrate

__all__ = ["INITS", "METHODS", "IdentificationResult", "calibrate"]
