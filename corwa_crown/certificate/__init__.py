"""Certificate conditions (torch modules, outputs > 0 = holds), their domains and checks."""
from .checks import check_all, check_domains, check_coupling, check_levels, goal_levels, hurwitz_certificate, steps_to_goal
from .conditions import (KINDS, CertificateConfig, Condition, ConditionModule, FixedCoefficients,
                         LiveCoefficients, Margins, build_conditions, condition_spec, freeze_coefficients)
from .domains import QueryLayout, barrier_layout, local_layout, lyapunov_layout, sample_boxes, state_layout

__all__ = ["check_all", "check_domains", "check_coupling", "check_levels", "goal_levels", "hurwitz_certificate", "steps_to_goal",
           "KINDS", "CertificateConfig", "Condition", "ConditionModule", "FixedCoefficients", "LiveCoefficients",
           "Margins", "build_conditions", "condition_spec", "freeze_coefficients", "QueryLayout",
           "barrier_layout", "local_layout", "lyapunov_layout", "sample_boxes", "state_layout"]
