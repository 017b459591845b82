"""cr_opt: strategy-guided trajectory optimisation (numpy + CasADi; never imports torch)."""

import os

# IPOPT's MUMPS calls the OpenBLAS bundled with CasADi, which starts a thread per core by default. On the
# 2-core machine an 80-iteration joint solve took 15.2 s either way, but the second thread spun: 12.3 s of
# system time. OpenBLAS reads this when CasADi loads the MUMPS plugin (at the first solve); a value set by
# the user is kept.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from cr_opt.scenario import Pose2, Scenario, ScenarioError, Vehicle, VehicleParams, load_scenario
from cr_opt.strategies import Strategies, StrategiesError, load_strategies

__all__ = [
    "Pose2", "Scenario", "ScenarioError", "Vehicle", "VehicleParams", "load_scenario",
    "Strategies", "StrategiesError", "load_strategies",
]
