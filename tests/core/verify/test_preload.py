"""No hard stop is armed while the heavy modules are still to be imported: a SIGALRM
inside ``import onnx`` once left a half-initialised module behind and every later
instance of that batch worker failed (``module 'onnx' has no attribute
'external_data_helper'``)."""
import subprocess
import sys
import textwrap
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]

# A fresh interpreter, so that nothing is imported yet; hard_stop is wrapped to record
# which heavy modules are missing each time one is entered.
PROBE = textwrap.dedent("""
    import sys, contextlib, json
    import numpy as np, torch
    import importlib
    dl_mod = importlib.import_module("corwa_crown.verify.deadline")
    from corwa_crown.verify.preload import HEAVY_MODULES
    missing_at_arm = []
    real = dl_mod.hard_stop
    @contextlib.contextmanager
    def spy(*a, **k):
        missing_at_arm.append([m for m in HEAVY_MODULES if m not in sys.modules])
        with real(*a, **k) as s:
            yield s
    dl_mod.hard_stop = spy
    api = importlib.import_module("corwa_crown.verify.api")
    inst = importlib.import_module("corwa_crown.verify.instance")
    api.hard_stop = spy; inst.hard_stop = spy
    from corwa_crown import Spec, export_onnx, write_vnnlib
    net = torch.nn.Sequential(torch.nn.Linear(2, 4), torch.nn.ReLU(), torch.nn.Linear(4, 1))
    with torch.no_grad():
        net[-1].bias.fill_(10.0)
    d = sys.argv[1]
    export_onnx(net, 2, d + "/n.onnx")
    write_vnnlib(Spec.all_nonnegative(-np.ones(2), np.ones(2), 1), d + "/p.vnnlib")
    mode = sys.argv[2]
    if mode == "files":
        r = inst.verify_files(d + "/n.onnx", d + "/p.vnnlib", 60.0)
    else:
        from corwa_crown.spec.vnnlib import read_vnnlib
        r = api.Verifier().verify(net, read_vnnlib(d + "/p.vnnlib"), timeout=60.0)
    print(json.dumps({"verdict": r.verdict, "missing": missing_at_arm}))
""")


def _probe(tmp_path, mode):
    out = subprocess.run([sys.executable, "-c", PROBE, str(tmp_path), mode], cwd=REPO,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    import json
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_verify_files_imports_everything_before_its_hard_stop(tmp_path):
    r = _probe(tmp_path, "files")
    assert r["verdict"] == "unsat"
    assert r["missing"] and all(m == [] for m in r["missing"]), r["missing"]


def test_verifier_imports_everything_before_its_hard_stop(tmp_path):
    r = _probe(tmp_path, "api")
    assert r["verdict"] == "unsat"
    assert r["missing"] and all(m == [] for m in r["missing"]), r["missing"]


def test_batch_worker_init_preloads():
    code = ("import sys; from corwa_crown.verify.batch import _worker_init; _worker_init(1); "
            "from corwa_crown.verify.preload import HEAVY_MODULES; "
            "print([m for m in HEAVY_MODULES if m not in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip().splitlines()[-1] == "[]"
