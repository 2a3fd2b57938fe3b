"""Simulation: closed-loop rollouts (a `lax.scan` carrying the filter state, with
infeasible-step policies) and sweeps (seeded parameter tables -> chunked vmapped batches of
rollouts -> typed results; local or Ray backends, checkpointed chunks and resume)."""

from ._rollout import POLICIES as POLICIES
from ._rollout import RELAX_PENALTY as RELAX_PENALTY
from ._rollout import Applied as Applied
from ._rollout import Fallback as Fallback
from ._rollout import Trajectory as Trajectory
from ._rollout import relaxed_command as relaxed_command
from ._rollout import rollout as rollout
from ._sweep import BACKENDS as BACKENDS
from ._sweep import CHUNK_FAILED as CHUNK_FAILED
from ._sweep import ChunkError as ChunkError
from ._sweep import ParameterTable as ParameterTable
from ._sweep import SweepResult as SweepResult
from ._sweep import check_backend as check_backend
from ._sweep import fingerprint as fingerprint
from ._sweep import sweep as sweep

__all__ = [
    "BACKENDS",
    "CHUNK_FAILED",
    "POLICIES",
    "RELAX_PENALTY",
    "Applied",
    "ChunkError",
    "Fallback",
    "ParameterTable",
    "SweepResult",
    "Trajectory",
    "check_backend",
    "fingerprint",
    "relaxed_command",
    "rollout",
    "sweep",
]
