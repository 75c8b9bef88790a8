"""corwa_crown.reuse: certify an N-agent system by reusing a verified q-agent certificate ("RedVer").

See transfer.py for the pipeline, maps.py for when a local query transfers, checks.py for
the scalable side-condition checks (no dense eigendecompositions).  Scenario-specific reuse
(e.g. the band-chain source of scenarios/band) lives in its scenario folder."""
from .assemble import Assembled, assemble, edge_arrays
from .checks import affine_sign, check_goal_level, check_hurwitz, check_levels, check_metzler, check_order_preserving
from .maps import AgentStructure, MapResult, agent_structure, agent_structures, find_map, local_mismatch
from .source import (SourceCertificate, agent_net_key, fake_verdicts, module_fingerprint, set_couplings,
                     share_agents, source_from_certificate, source_from_nets, tie_agents)
from .transfer import ReuseReport, chain_target, reuse_certificate, run_checks

__all__ = ["Assembled", "assemble", "edge_arrays", "affine_sign", "check_goal_level", "check_hurwitz",
           "check_levels", "check_metzler", "check_order_preserving", "AgentStructure", "MapResult",
           "agent_structure", "agent_structures", "find_map", "local_mismatch", "SourceCertificate",
           "agent_net_key", "fake_verdicts", "module_fingerprint", "set_couplings", "source_from_nets",
           "tie_agents", "share_agents", "source_from_certificate", "ReuseReport", "chain_target", "reuse_certificate", "run_checks"]
