"""The comparison runner: methods x seeds trained as Ray Tune trials, evaluated on devices, aggregated over seeds.

Only this package imports Ray (the ``compare`` extra), and only when trials have to run.
"""

from sb3_modec.compare.experiment import Experiment, load_experiment
from sb3_modec.compare.runner import ComparisonRun, run_comparison, train_comparison

__all__ = ["ComparisonRun", "Experiment", "load_experiment", "run_comparison", "train_comparison"]
