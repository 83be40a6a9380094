"""enkmp: a benchmark suite for NMPC motion planning over a neural-network vehicle model.

    import enkmp, scenarios, solvers
    episode = enkmp.closed_loop(scenarios.load("overtake"), solvers.make("random_shooting"), steps=100)
    print(enkmp.metrics.summarize(episode))
"""
from . import metrics
from .closed_loop import Episode, closed_loop

__version__ = "0.1.0"
__all__ = ["Episode", "closed_loop", "metrics", "__version__"]
