"""The progressive stages of paper section 4. Each ``build_*`` function makes a problem from data; solving
it is separate (``Problem.solve``). ``cr_opt.solve`` runs them in order."""

from cr_opt.stages.joint import JointInit, build_joint, build_pair_dual, dense_check, pair_selection
from cr_opt.stages.nlp import NLP, Problem, Solution
from cr_opt.stages.obca import build_static_dual_ws, static_selection
from cr_opt.stages.single import bezier_states, build_guided, build_obca

__all__ = ["NLP", "JointInit", "Problem", "Solution", "bezier_states", "build_guided", "build_joint",
           "build_obca", "build_pair_dual", "build_static_dual_ws", "dense_check", "pair_selection",
           "static_selection"]
