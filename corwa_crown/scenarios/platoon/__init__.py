"""The vehicle platoon: q followers behind an exogenous leader (system.py), its
certificate nets and priors (nets.py), the main demo (demo.py), Table-1 simulation
(sim/, simulate.py), VNN-COMP benchmark generation (benchmark.py) and reuse
targets (targets.py)."""
from ..registry import Option, Scenario, executor_options

SCENARIO = Scenario(
    name="platoon",
    summary="train and verify the 3-follower platoon certificate (default demo)",
    system="corwa_crown.scenarios.platoon.system:platoon_factory",
    demo="corwa_crown.scenarios.platoon.cli:run_demo_cli",
    demo_options=(
        Option(("--config",), {"default": None, "help": "training config YAML (default configs/train_platoon_learned.yaml, "
                                                        "or _ci with --quick)"}),
        Option(("--no-sim",), {"action": "store_true", "help": "skip the closed-loop simulation table"}),
        Option(("--noncoop",), {"action": "store_true", "help": "also train the non-cooperative baseline "
                                                                "(diagonal couplings) and add it to the table"}),
    ) + executor_options(),
    simulate="corwa_crown.scenarios.platoon.simulate:run_cli",
    simulate_options=(
        Option(("--config",), {"default": None, "help": "platoon YAML (default: configs/platoon.yaml if present, "
                                                        "else built-in defaults)"}),
        Option(("--profiles",), {"nargs": "+", "default": ["constant", "random", "trace"],
                                 "choices": ["constant", "random", "trace"],
                                 "help": "leader profiles (default all three)"}),
        Option(("--fresh-nets",), {"action": "store_true", "help": "also simulate freshly built (untrained) nets"}),
        Option(("--imitation",), {"action": "store_true", "help": "also simulate the imitation-trained neural "
                                                                  "nominal (fit_nominal_policy, seed 0)"}),
        Option(("--ttc-cap",), {"type": float, "default": None, "help": "TTC cap in seconds (default 100)"}),
        Option(("--mc-runs",), {"type": int, "default": 1000, "help": "Monte Carlo check runs per controller, "
                                                                      "configured leader (default 1000; 0 = skip)"}),
        Option(("--plot-steps",), {"type": int, "default": 600, "help": "steps in the plotted rollouts (default 600)"}),
    ),
)
