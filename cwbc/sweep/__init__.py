"""Sweeps: a grid of set-ups (seeds, phantoms, scenarios, plants, any config field) for
``simulate`` or ``broncho`` trials, run as one pool of tasks, resumable, summarized in one table
per metric and, for two settings or two result folders, compared trial by trial
(``cwbc sweep``; see ``docs/howto/sweep.md``).

:mod:`~cwbc.sweep.spec` reads and checks the TOML spec, :mod:`~cwbc.sweep.run` runs and stores
the trials, :mod:`~cwbc.sweep.tables` writes the tables and :mod:`~cwbc.sweep.paired` the paired
comparison.
"""

from .paired import compare_dirs, compare_pairs, paired_comparison, paired_markdown, write_paired
from .run import plan_status, run_sweep, tables_from_dir
from .spec import Cell, SpecError, SweepSpec, load_spec, parse_spec
from .store import load_trials, read_plan
from .tables import METRICS, Metric, build_tables, tables_markdown, write_tables

__all__ = [
    "Cell",
    "SpecError",
    "SweepSpec",
    "load_spec",
    "parse_spec",
    "run_sweep",
    "tables_from_dir",
    "plan_status",
    "read_plan",
    "load_trials",
    "METRICS",
    "Metric",
    "build_tables",
    "tables_markdown",
    "write_tables",
    "compare_pairs",
    "compare_dirs",
    "paired_comparison",
    "paired_markdown",
    "write_paired",
]
