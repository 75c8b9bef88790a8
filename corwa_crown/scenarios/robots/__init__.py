"""The omnidirectional robot team: system, continuous-time plant and nominal law
(system.py, continuous.py, nominal.py), certificate, queries and margins
(certificate.py, queries.py, margins.py, theorem3.py, reference.py), the policy
with its neighbourhood encoder (policy.py), CEGIS (cegis.py), demo, metrics, plots."""
from ..registry import Option, Scenario, executor_options

SCENARIO = Scenario(
    name="robots",
    summary="omnidirectional robot team: MLP / DeepSets / GNN ablation, every query verified on the "
            "continuous-time plant; report.json says exactly what is proven (the verification runs on "
            "min(2, CPUs) worker processes unless --workers says otherwise)",
    system="corwa_crown.scenarios.robots.system:robots_factory",
    demo="corwa_crown.scenarios.robots.cli:run_demo_cli",
    demo_options=(
        Option(("--margins",), {"default": None, "choices": ["sampled", "euler", "theorem3"],
                                "help": "which plant the queries are about: sampled (default; the continuous-time "
                                        "plant with wheels held over each period, sound bound), euler (the "
                                        "forward-Euler model only) or theorem3 (Euler model minus the paper's "
                                        "margins, built from estimates)"}),
    ) + executor_options(),
)
