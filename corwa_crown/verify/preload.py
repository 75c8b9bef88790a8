"""Heavy imports done before a hard stop can be armed.

``hard_stop`` (deadline.py) raises at the next bytecode, wherever it is: inside an
``import`` it leaves a half-initialised module in ``sys.modules`` (seen: ``onnx``
without ``external_data_helper`` after a 2 s timeout on a loaded machine), and every
later instance in that process then fails with an ``error`` row.  A process that
verifies more than one instance (a batch worker, a Python caller) therefore imports
these modules outside any hard stop; the time counts against the first deadline all
the same, because the phase checks after it see the clock.  ``corwa verify`` needs
none of this: its run is one forked child that dies with the timeout.
"""
from __future__ import annotations

import importlib

#: what loading, bounding and confirming an instance imports lazily
HEAVY_MODULES = (
    "onnx", "onnx.helper", "onnx.numpy_helper", "onnx.external_data_helper",
    "corwa_crown.spec.ort", "corwa_crown.spec.onnx_load", "corwa_crown.spec.vnnlib",
    "corwa_crown.verify.lirpa_adapter", "corwa_crown.verify.confirm",
)


def preload_heavy_modules() -> None:
    """Import every module of :data:`HEAVY_MODULES` (cheap once they are loaded)."""
    for name in HEAVY_MODULES:
        importlib.import_module(name)
