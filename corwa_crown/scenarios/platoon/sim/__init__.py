"""corwa_crown.scenarios.platoon.sim: batched platoon rollouts, Table-1 metrics, tables and plots."""
from .metrics import (DEFAULT_TTC_CAP_S, DEFAULT_TTC_THRESHOLD_S, compute_metrics, goal_steps, in_box_all_time,
                      ttc_samples)
from .plots import plot_contours, plot_rollout
from .rollout import (Controller, RolloutResult, nets_controller, nominal_controller, policies_controller,
                      rollout, rollout_values, sample_initial_states)
from .table import leader_profiles, markdown_table, monte_carlo_check, simulate_table

__all__ = ["DEFAULT_TTC_CAP_S", "DEFAULT_TTC_THRESHOLD_S", "compute_metrics", "goal_steps", "in_box_all_time",
           "ttc_samples", "plot_contours", "plot_rollout", "Controller", "RolloutResult", "nets_controller",
           "nominal_controller", "policies_controller", "rollout", "rollout_values", "sample_initial_states",
           "leader_profiles", "markdown_table", "monte_carlo_check", "simulate_table"]
