"""Forecasts over a horizon under the robot's plan: forecast problems from datasets with plans,
models trained on a rollout loss, every baseline, and the horizon table (docs/RESULTS.md §13)."""
