"""corwa_crown.sim: batched platoon rollouts, Table-1 metrics, tables and plots."""
from .metrics import DEFAULT_TTC_CAP_S, compute_metrics, goal_steps, in_box_all_time, ttc_samples
from .rollout import (Controller, RolloutResult, nets_controller, nominal_controller, rollout, rollout_values,
                      sample_initial_states)
from .plots import plot_contours, plot_rollout
from .table import leader_profiles, markdown_table, monte_carlo_check, simulate_table

__all__ = ["DEFAULT_TTC_CAP_S", "compute_metrics", "goal_steps", "in_box_all_time", "ttc_samples", "Controller",
           "RolloutResult", "nets_controller", "nominal_controller", "rollout", "rollout_values",
           "sample_initial_states", "plot_contours", "plot_rollout", "leader_profiles", "markdown_table", "monte_carlo_check", "simulate_table"]
