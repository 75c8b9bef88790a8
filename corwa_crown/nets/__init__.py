"""Certificate networks: V (positive definite), h, pi (bounded), couplings (Metzler)."""
from .barrier import BarrierNet
from .coupling import CouplingMatrix, NonnegVector, chain_edges
from .factory import (CertificateNets, NetsConfig, build_nets, component_edges, coupling_edges,
                      local_box)
from .lyapunov import LyapunovNet
from .mlp import MLP, Normalize
from .policy import BoundedPolicy, fit_nominal_policy, imitate

__all__ = ["BarrierNet", "CouplingMatrix", "NonnegVector", "chain_edges", "CertificateNets",
           "NetsConfig", "build_nets", "component_edges", "coupling_edges", "local_box", "LyapunovNet",
           "MLP", "Normalize", "BoundedPolicy", "fit_nominal_policy", "imitate"]
