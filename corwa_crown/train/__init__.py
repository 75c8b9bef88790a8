"""CEGIS training of certificates: losses, data + counterexample buffer, the loop, priors."""
from .agents import AgentFreezer, condition_fingerprint, depends_on
from .cegis import Cegis, CegisResult, QueryRecord, attack, query_cost
from .config import FAMILY, LossConfig, TrainConfig
from .data import ConditionData, CounterexampleBuffer, gaussian_variants, home_box
from .losses import condition_loss, ctrl_loss, hinge, total_loss
from .priors import apply_lyapunov_prior, closed_loop_jacobian, eigen_lyapunov_directions

__all__ = ["AgentFreezer", "condition_fingerprint", "depends_on", "Cegis", "CegisResult", "QueryRecord", "attack",
           "query_cost", "FAMILY", "LossConfig", "TrainConfig", "ConditionData", "CounterexampleBuffer",
           "gaussian_variants", "home_box", "condition_loss", "ctrl_loss", "hinge", "total_loss",
           "apply_lyapunov_prior", "closed_loop_jacobian", "eigen_lyapunov_directions"]
