"""Feasible-space geometry: the volume of `U_c = {u | A u <= b}` five ways, its gradients,
and compatibility diagnostics (paper section IV-C/D). One method per file.

`volume(P, method, **options)` and `volume_result` dispatch through a registry of
:class:`Estimator` objects: `estimator(name)` returns one, with its `name`, whether it is
`differentiable` (Monte Carlo is not), the dimensions `dims` it supports (exact: m = 1,
2, 3), its accepted `options`, the `required` ones and whether it `takes_ball` (a
warm-start Chebyshev ball: the ellipsoid); `METHODS` lists the names.
"""

from ._chebyshev import ChebyshevBall as ChebyshevBall
from ._chebyshev import bounding_box as bounding_box
from ._chebyshev import chebyshev_ball as chebyshev_ball
from ._chebyshev import unit_ball_volume as unit_ball_volume
from ._diagnostics import Diagnostics as Diagnostics
from ._diagnostics import diagnose as diagnose
from ._ellipsoid import Ellipsoid as Ellipsoid
from ._ellipsoid import ellipsoid_volume as ellipsoid_volume
from ._ellipsoid import inscribed_ellipsoid as inscribed_ellipsoid
from ._status import GeometryStatus as GeometryStatus
from ._status import flat_tol as flat_tol
from ._volume import METHODS as METHODS
from ._volume import Estimator as Estimator
from ._volume import VolumeResult as VolumeResult
from ._volume import estimator as estimator
from ._volume import volume as volume
from ._volume import volume_result as volume_result

__all__ = [
    "METHODS",
    "ChebyshevBall",
    "Diagnostics",
    "Ellipsoid",
    "Estimator",
    "GeometryStatus",
    "VolumeResult",
    "bounding_box",
    "chebyshev_ball",
    "diagnose",
    "ellipsoid_volume",
    "estimator",
    "flat_tol",
    "inscribed_ellipsoid",
    "unit_ball_volume",
    "volume",
    "volume_result",
]
