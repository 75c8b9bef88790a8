"""torch.clamp reaches auto_LiRPA in different ONNX forms depending on the exporter's state
(after any torch.onnx.export in the process its limits arrive as Cast(Constant) inputs, and
a missing limit as an empty prim::Constant).  Every form must be bounded soundly."""
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]

CODE = r"""
import sys, tempfile, torch
sys.path.insert(0, "tests/core/verify")
from corwa_crown.spec.onnx_export import export_onnx
if sys.argv[1] == "after-export":
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.ReLU(), torch.nn.Linear(4, 1))
    export_onnx(net, 3, tempfile.mktemp(suffix=".onnx"))
import test_lirpa_soundness as T
for dt in (torch.float32, torch.float64):
    T.test_operator_sound("clamp_native", dt)
print("ok")
"""


def _run(mode):
    return subprocess.run([sys.executable, "-c", CODE, mode], cwd=REPO, capture_output=True, text=True,
                          timeout=300)


def test_clamp_sound_in_a_fresh_process():
    r = _run("fresh")
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-2000:]


def test_clamp_sound_after_an_onnx_export():
    r = _run("after-export")
    assert r.returncode == 0 and r.stdout.strip().endswith("ok"), r.stderr[-2000:]
