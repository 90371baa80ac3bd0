"""Work around runs: training, evaluation (Table 1), sweeps and their report, the viewer."""
