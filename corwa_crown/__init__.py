"""corwa-crown: certified multi-agent control with CROWN-verified neural certificates.

Public API (importing this package does not import auto_LiRPA; the verifier loads it
on first use):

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
from .spec.spec import Case, Spec, SpecError, Term
from .spec.vnnlib import VnnlibError, parse_vnnlib, read_vnnlib, write_vnnlib
from .spec.onnx_error import OnnxError
from .spec.onnx_load import load_onnx
from .spec.onnx_export import export_onnx
from .verify.api import Verifier, VerifyConfig, verify
from .verify.bab import BabConfig
from .verify.result import Counterexample, VerifyResult
from .systems.registry import make, register
from . import scenarios  # registers the built-in scenarios and their systems (platoon, band, robots)
from .scenarios import Scenario, register_scenario
from .certify import Certificate, CertifyConfig, certify, load_certificate, load_certify_config, load_source
from .reuse import reuse_certificate
from .scenarios.band.queries import BandConfig
from .scenarios.band.certify import certify_band, load_band_source
from .scenarios.band.reuse import reuse_band

__version__ = "0.1.0"

__all__ = [
    "Case", "Spec", "SpecError", "Term",
    "VnnlibError", "parse_vnnlib", "read_vnnlib", "write_vnnlib",
    "OnnxError", "load_onnx", "export_onnx",
    "Verifier", "VerifyConfig", "verify", "BabConfig", "Counterexample", "VerifyResult",
    "make", "register", "Scenario", "register_scenario", "load_source", "Certificate", "CertifyConfig", "certify", "load_certificate",
    "load_certify_config", "reuse_certificate", "BandConfig", "certify_band", "load_band_source", "reuse_band",
]
