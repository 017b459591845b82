"""The grid planner: joint-state A* over the grid rules (a strategy source and an optimality reference),
and the replay check of any strategies file."""

from cr_torchrl.planner.check import CheckReport, check_strategies
from cr_torchrl.planner.search import PlanResult, plan

__all__ = ["CheckReport", "PlanResult", "check_strategies", "plan"]
