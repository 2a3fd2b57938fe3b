"""The paper's case studies and the demo: scenario data (``scenarios/*.toml``, read by one
typed, validated loader) plus thin runners over the library.

Each study module is a :class:`Study` (``build``, ``batch``, ``one_run``, ``measure``;
:data:`STUDIES` by name) whose commands take a typed scenario
(``Scenario.load(path).replace(**overrides)``) and return a typed :class:`Result`
(``to_json``, ``to_markdown``, ``write``, ``load``)."""

from . import crowd, crowd_tune, dubins, hospital, hospital_compare, table1, three_circles
from ._prototype import RowChoices as RowChoices
from ._results import check_out as check_out
from ._scenario import CrowdScenario as CrowdScenario
from ._scenario import DubinsScenario as DubinsScenario
from ._scenario import FSParams as FSParams
from ._scenario import HospitalScenario as HospitalScenario
from ._scenario import MPCParams as MPCParams
from ._scenario import Scenario as Scenario
from ._scenario import ScenarioError as ScenarioError
from ._scenario import ThreeCirclesScenario as ThreeCirclesScenario
from ._study import Result as Result
from ._study import Study as Study
from .crowd import CrowdRun as CrowdRun
from .crowd import KvSweep as KvSweep
from .crowd_tune import TuneComparison as TuneComparison
from .crowd_tune import TuneResult as TuneResult
from .dubins import DubinsResult as DubinsResult
from .hospital import HospitalRun as HospitalRun
from .hospital_compare import HospitalComparison as HospitalComparison
from .table1 import AblationResult as AblationResult
from .table1 import Table1Result as Table1Result
from .three_circles import ThreeCirclesRun as ThreeCirclesRun

__all__ = [
    "STUDIES",
    "AblationResult",
    "CrowdRun",
    "CrowdScenario",
    "DubinsResult",
    "DubinsScenario",
    "FSParams",
    "HospitalComparison",
    "HospitalRun",
    "HospitalScenario",
    "KvSweep",
    "MPCParams",
    "Result",
    "RowChoices",
    "Scenario",
    "ScenarioError",
    "Study",
    "Table1Result",
    "ThreeCirclesRun",
    "ThreeCirclesScenario",
    "TuneComparison",
    "TuneResult",
    "check_out",
    "crowd",
    "crowd_tune",
    "dubins",
    "hospital",
    "hospital_compare",
    "table1",
    "three_circles",
]

#: the studies by name, each a :class:`Study`
STUDIES: dict[str, Study] = {
    "crowd": crowd,  # type: ignore[dict-item]
    "hospital": hospital,  # type: ignore[dict-item]
    "three_circles": three_circles,  # type: ignore[dict-item]
    "dubins": dubins,  # type: ignore[dict-item]
}
