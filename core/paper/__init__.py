"""The paper's experiments: its scenes (:mod:`core.paper.scenarios`), the table of social
against naive plans over them (:mod:`core.paper.experiments`) and the figures
(:mod:`core.paper.figures`)."""

from core.paper.experiments import PAPER_TABLE_I, ScenarioResult, markdown_table, run_experiments
from core.paper.figures import plan_figure, png_bytes, render_png, tree_figure
from core.paper.scenarios import SCENARIOS, TIME_SCENARIOS, Scenario, scenario

__all__ = ["PAPER_TABLE_I", "SCENARIOS", "Scenario", "ScenarioResult", "TIME_SCENARIOS",
           "markdown_table", "plan_figure", "png_bytes", "render_png", "run_experiments",
           "scenario", "tree_figure"]
