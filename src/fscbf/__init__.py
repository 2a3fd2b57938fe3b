"""fscbf: feasible-space control barrier functions.

Many CBF/HOCBF conditions of a control-affine robot plus its input bounds form the
feasible control polytope `U_c(x) = {u | A(x) u <= b(x)}`; the CBF-QP fails exactly when
it is empty. fscbf builds that polytope by automatic differentiation and solves the QP
exactly, with a status that says when and why it failed. The FS-CBF-QP adds a barrier on
the polytope's volume that keeps it from collapsing (paper eq. (12)).
"""

from importlib.metadata import PackageNotFoundError, version

from . import barriers as barriers
from . import dynamics as dynamics
from . import geometry as geometry
from . import humans as humans
from . import nominal as nominal
from . import reachability as reachability
from . import scene as scene
from .barriers import HOCBF as HOCBF
from .compiled import CompiledStep as CompiledStep
from .compiled import compile_step as compile_step
from .constraints import feasible_polytope as feasible_polytope
from .controllers import CBFQP as CBFQP
from .controllers import CONTROLLERS as CONTROLLERS
from .controllers import FSCBFQP as FSCBFQP
from .controllers import AbstractFilter as AbstractFilter
from .controllers import FilterResult as FilterResult
from .controllers import FilterState as FilterState
from .controllers import FSInfo as FSInfo
from .controllers import MPCInfo as MPCInfo
from .controllers import StepStatus as StepStatus
from .geometry import GeometryStatus as GeometryStatus
from .geometry import chebyshev_ball as chebyshev_ball
from .geometry import diagnose as diagnose
from .geometry import inscribed_ellipsoid as inscribed_ellipsoid
from .geometry import volume as volume
from .geometry import volume_result as volume_result
from .mpc import CBFMPC as CBFMPC
from .mpc import FSCBFMPC as FSCBFMPC
from .mpc import MPCState as MPCState
from .polytope import Box as Box
from .polytope import Polytope as Polytope
from .qp import QPResult as QPResult
from .qp import QPStatus as QPStatus
from .qp import cbf_qp as cbf_qp
from .qp import solve_qp as solve_qp
from .scene import Env as Env
from .scene import Group as Group
from .sim import Applied as Applied
from .sim import Trajectory as Trajectory
from .sim import rollout as rollout

__all__ = [
    "CBFMPC",
    "CBFQP",
    "CONTROLLERS",
    "FSCBFMPC",
    "FSCBFQP",
    "HOCBF",
    "AbstractFilter",
    "Applied",
    "Box",
    "CompiledStep",
    "Env",
    "FSInfo",
    "FilterResult",
    "FilterState",
    "GeometryStatus",
    "Group",
    "MPCInfo",
    "MPCState",
    "Polytope",
    "QPResult",
    "QPStatus",
    "StepStatus",
    "Trajectory",
    "cbf_qp",
    "chebyshev_ball",
    "compile_step",
    "diagnose",
    "feasible_polytope",
    "inscribed_ellipsoid",
    "rollout",
    "solve_qp",
    "volume",
    "volume_result",
]

try:
    __version__ = version("fscbf")
except PackageNotFoundError:  # running from a source tree without installation
    __version__ = "0.0.0+unknown"
