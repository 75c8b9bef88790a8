"""corwa_crown.sim: generic closed-loop rollouts of any InterconnectedSystem, safety /
reach metrics and a state plot.  Scenario plug-ins add their own metrics and plots
(e.g. the platoon's Table 1 in scenarios/platoon/sim)."""
from .closed_loop import ClosedLoopRun, closed_loop, policy_controller, reach_avoid_metrics
from .plots import plot_states

__all__ = ["ClosedLoopRun", "closed_loop", "policy_controller", "reach_avoid_metrics", "plot_states"]
