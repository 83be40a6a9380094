"""Scripts that redraw the paper's figures and Table I from the results store.

Each module is runnable (``python -m paper_figures.<name>``) and reachable through
``enkmp figures``; each reads the store, runs through the harness only what is missing,
writes PNG and PDF, and says in its docstring which paper figure it redraws and what differs.
"""
FIGURES = ("table1", "fig1_trajectories", "fig2_controls", "fig3_cost", "pareto", "uncertainty")
