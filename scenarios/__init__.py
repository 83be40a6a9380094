"""What to plan: vehicle models, the road, traffic and scenario files.

    scenario = scenarios.load("overtake")          # or a path to a TOML file
    problem = scenario.problem_at(k, x)            # a solvers.Problem
"""
from .bicycle import BicycleModel
from .nn_model import NNModel
from .road import Road
from .scenario import BUILTIN, SPLITS, Scenario, ScenarioError, load, parse, variants

__all__ = ["BicycleModel", "NNModel", "Road", "Scenario", "ScenarioError", "BUILTIN", "SPLITS", "load", "parse",
           "variants"]
