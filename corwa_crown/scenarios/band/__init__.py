"""The speed-band chain certificate of the platoon (docs/theory.md 6.2): designed
queries (queries.py), their verification (certify.py), reuse to long chains
(reuse.py), chain simulations (sim.py) and ``corwa band-certify`` (cli.py)."""
from ..registry import Scenario

SCENARIO = Scenario(
    name="band",
    summary="speed-band chain certificate of a platoon source, reusable to long chains (corwa band-certify)",
    reuse="corwa_crown.scenarios.band.cli:reuse_cli",
    report_kinds=("band_chain",),
    commands=("corwa_crown.scenarios.band.cli:COMMAND",),
)
