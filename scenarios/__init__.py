"""What to plan: vehicle models, the road, traffic and scenario files.

    scenario = scenarios.load("overtake")          # or a path to a TOML file
    problem = scenario.problem_at(k, x)            # a solvers.Problem
"""
from .bicycle import BicycleModel
from .errors import ScenarioError
from .loader import SPLITS, load, variants
from .nn_model import NNModel
from .road import Road
from .scenario import BUILTIN, Scenario, is_random, parse

__all__ = ["BicycleModel", "NNModel", "Road", "Scenario", "ScenarioError", "BUILTIN", "SPLITS", "load", "parse", "is_random",
           "variants"]
