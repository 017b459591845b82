"""cr_opt: strategy-guided trajectory optimisation (numpy + CasADi; never imports torch)."""

from cr_opt.scenario import Pose2, Scenario, ScenarioError, Vehicle, VehicleParams, load_scenario
from cr_opt.strategies import Strategies, StrategiesError, load_strategies

__all__ = [
    "Pose2", "Scenario", "ScenarioError", "Vehicle", "VehicleParams", "load_scenario",
    "Strategies", "StrategiesError", "load_strategies",
]
