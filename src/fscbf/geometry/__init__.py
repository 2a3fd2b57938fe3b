"""Feasible-space geometry: the volume of `U_c = {u | A u <= b}` five ways, its gradients,
and compatibility diagnostics (paper section IV-C/D). One method per file."""

from ._chebyshev import ChebyshevBall as ChebyshevBall
from ._chebyshev import bounding_box as bounding_box
from ._chebyshev import chebyshev_ball as chebyshev_ball
from ._chebyshev import unit_ball_volume as unit_ball_volume
from ._diagnostics import Diagnostics as Diagnostics
from ._diagnostics import diagnose as diagnose
from ._ellipsoid import Ellipsoid as Ellipsoid
from ._ellipsoid import inscribed_ellipsoid as inscribed_ellipsoid
from ._status import GeometryStatus as GeometryStatus
from ._volume import METHODS as METHODS
from ._volume import VolumeResult as VolumeResult
from ._volume import volume as volume
from ._volume import volume_result as volume_result
