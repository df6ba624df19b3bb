"""Experiment entry points: grids of runs on Ray (:mod:`sweep`) and their rliable aggregation (:mod:`report`)."""

from sb3_dpc.experiments.cells import Cell, execute_cell
from sb3_dpc.experiments.grid import model_error_cells, train_cells
from sb3_dpc.experiments.sweep import read_rows, run_sweep

__all__ = ["Cell", "execute_cell", "model_error_cells", "read_rows", "run_sweep", "train_cells"]
