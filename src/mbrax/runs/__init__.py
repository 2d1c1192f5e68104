"""Run directories: config, metrics, plots, saved models, checkpoints and resume."""
