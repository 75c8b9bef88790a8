"""corwa-crown: certified multi-agent control with CROWN-verified neural certificates.

Public API (importing this package imports neither torch nor auto_LiRPA: each name
below is loaded on first use, so ``corwa --help`` and ``corwa verify`` start in a
fraction of a second and can arm their deadline before the heavy imports):

    Spec, Case, Term, SpecError          verification specifications (spec.spec)
    read_vnnlib, write_vnnlib, VnnlibError   VNN-LIB 1.0 (VNN-COMP subset)
    load_onnx, export_onnx, OnnxError    ONNX <-> torch modules the verifier bounds
    verify, Verifier, VerifyConfig, BabConfig, VerifyResult, Counterexample
    make, register                       the system registry (systems.registry)
    Scenario, register_scenario          scenario plug-ins (scenarios.registry)
    certify, CertifyConfig, Certificate, load_certificate, load_certify_config, load_source
    reuse_certificate                    certificate transfer to larger systems
    certify_band, load_band_source, reuse_band, BandConfig
                                         the speed-band chain certificate and its reuse
                                         to long platoons (docs/theory.md 6.2)
"""
import importlib as _importlib
import sys as _sys
import types as _types

# Two public functions share their name with a submodule (certify(), verify()).  The
# import system binds every imported submodule as an attribute of its package, which
# would replace the lazily loaded function by the module whenever some code imports
# corwa_crown.certify or corwa_crown.verify.*; this package ignores that binding for
# these names, so `corwa_crown.certify` is always the function (as it always was).
_FUNCTIONS_NAMED_LIKE_SUBMODULES = frozenset({"certify", "verify"})


class _Package(_types.ModuleType):
    def __setattr__(self, name, value):
        if name in _FUNCTIONS_NAMED_LIKE_SUBMODULES and isinstance(value, _types.ModuleType):
            return
        super().__setattr__(name, value)


_sys.modules[__name__].__class__ = _Package

from .systems.registry import make, register  # light: no torch until a system is built
from . import scenarios  # registers the built-in scenarios and their systems (platoon, band, robots)
from .scenarios import Scenario, register_scenario

# name -> module it is imported from on first use (PEP 562)
_LAZY = {
    "Case": "spec.spec", "Spec": "spec.spec", "SpecError": "spec.spec", "Term": "spec.spec",
    "VnnlibError": "spec.vnnlib", "parse_vnnlib": "spec.vnnlib", "read_vnnlib": "spec.vnnlib",
    "write_vnnlib": "spec.vnnlib",
    "OnnxError": "spec.onnx_error", "load_onnx": "spec.onnx_load", "export_onnx": "spec.onnx_export",
    "Verifier": "verify.api", "VerifyConfig": "verify.api", "verify": "verify.api",
    "BabConfig": "verify.bab", "Counterexample": "verify.result", "VerifyResult": "verify.result",
    "Certificate": "certify", "CertifyConfig": "certify", "certify": "certify",
    "load_certificate": "certify", "load_certify_config": "certify", "load_source": "certify",
    "reuse_certificate": "reuse",
    "BandConfig": "scenarios.band.queries", "certify_band": "scenarios.band.certify",
    "load_band_source": "scenarios.band.certify", "reuse_band": "scenarios.band.reuse",
}


def __getattr__(name):
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(_importlib.import_module(f"{__name__}.{mod}"), name)
    globals()[name] = value  # once loaded, a plain attribute
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


__version__ = "0.1.0"

__all__ = [
    "Case", "Spec", "SpecError", "Term",
    "VnnlibError", "parse_vnnlib", "read_vnnlib", "write_vnnlib",
    "OnnxError", "load_onnx", "export_onnx",
    "Verifier", "VerifyConfig", "verify", "BabConfig", "Counterexample", "VerifyResult",
    "make", "register", "Scenario", "register_scenario", "load_source", "Certificate", "CertifyConfig", "certify", "load_certificate",
    "load_certify_config", "reuse_certificate", "BandConfig", "certify_band", "load_band_source", "reuse_band",
]
