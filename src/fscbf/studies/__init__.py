"""The paper's case studies and the demo: scenario data (``scenarios/*.toml``, read by one
typed, validated loader) plus thin runners over the library."""

from ._scenario import CrowdScenario as CrowdScenario
from ._scenario import DubinsScenario as DubinsScenario
from ._scenario import HospitalScenario as HospitalScenario
from ._scenario import Scenario as Scenario
from ._scenario import ScenarioError as ScenarioError
from ._scenario import ThreeCirclesScenario as ThreeCirclesScenario
