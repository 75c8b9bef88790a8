"""``corwa verify --timeout T`` keeps its deadline from the process's start, even when
the heavy imports themselves are slow (``import torch`` took 12 s on a loaded machine):
the command line imports nothing heavy before its arguments are parsed and its hard
stop is armed, and an expiry during start-up is a VNN-COMP ``timeout`` result."""
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]
HEAVY = ("torch", "numpy", "onnx", "onnxruntime", "auto_LiRPA", "scipy", "matplotlib")
INSTANCE = REPO / "vnnlib" / "corwa_platoon"


def _env(*front):
    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(p) for p in front] + [str(REPO)]))


def _slow_torch(tmp_path, seconds=60):
    """A stand-in ``torch`` package that only sleeps on import: the real import, slowed down."""
    pkg = tmp_path / "stand_in" / "torch"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(f"import time\ntime.sleep({seconds})\n")
    return pkg.parent


def _instance():
    """(onnx, vnnlib) of the shipped benchmark's first row (never read: the run times out first)."""
    onnx_rel, vnnlib_rel = (INSTANCE / "instances.csv").read_text().splitlines()[0].split(",")[:2]
    return INSTANCE / onnx_rel.strip(), INSTANCE / vnnlib_rel.strip()


def test_timeout_during_a_slow_heavy_import_is_a_timeout_result(tmp_path):
    T = 2.0
    onnx_path, spec_path = _instance()
    out = tmp_path / "result.txt"
    t = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "corwa_crown.cli", "verify", str(onnx_path), str(spec_path),
                        "--timeout", str(T), "--no-progress", "--result-file", str(out)],
                       cwd=REPO, env=_env(_slow_torch(tmp_path)), capture_output=True, text=True, timeout=50)
    elapsed = time.monotonic() - t
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.startswith("timeout"), p.stdout
    assert "timeout during start-up" in p.stdout and "wall-clock cap" in p.stdout, p.stdout
    assert out.read_text() == "timeout\n"
    # the VNN-COMP clock: from launch (before the interpreter started) to exit
    assert elapsed < T + 2.0, (elapsed, p.stdout, "load average", os.getloadavg())


def test_a_long_c_call_is_killed_on_time(tmp_path):
    """A step the in-process hard stop cannot interrupt (one C call that holds the main
    thread: here hashlib's PBKDF2 for minutes, standing in for a torch JIT pass over a huge
    graph): the light parent process kills the worker and prints the timeout itself."""
    T = 2.0
    pkg = tmp_path / "stand_in" / "torch"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("import hashlib\nhashlib.pbkdf2_hmac('sha256', b'x', b'y', 10 ** 9)\n")
    onnx_path, spec_path = _instance()
    out = tmp_path / "result.txt"
    t = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "corwa_crown.cli", "verify", str(onnx_path), str(spec_path),
                        "--timeout", str(T), "--no-progress", "--result-file", str(out)],
                       cwd=REPO, env=_env(pkg.parent), capture_output=True, text=True, timeout=50)
    elapsed = time.monotonic() - t
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.startswith("timeout") and "timeout during start-up (killed)" in p.stdout, p.stdout
    assert len(p.stdout.splitlines()) == 1, p.stdout   # one result line: the killed worker printed none
    assert out.read_text() == "timeout\n"
    assert elapsed < T + 2.0, (elapsed, p.stdout, "load average", os.getloadavg())


def test_errors_of_the_worker_still_reach_the_user(tmp_path):
    p = subprocess.run([sys.executable, "-m", "corwa_crown.cli", "verify", str(tmp_path / "none.onnx"),
                        str(tmp_path / "none.vnnlib"), "--timeout", "60", "--no-progress"],
                       cwd=REPO, env=_env(), capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, (p.stdout, p.stderr[-2000:])
    assert p.stdout.startswith("error") and "no such ONNX file" in p.stderr, (p.stdout, p.stderr[-2000:])


def test_help_imports_nothing_heavy():
    code = ("import sys\nfrom corwa_crown import cli\n"
            "for argv in (['--help'], ['verify', '--help'], ['batch', '--help']):\n"
            "    try:\n        cli.main(argv)\n    except SystemExit:\n        pass\n"
            f"print('HEAVY', sorted(m for m in {HEAVY!r} if m in sys.modules))\n")
    p = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=_env(), capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "HEAVY []" in p.stdout, p.stdout[-2000:]
    # `corwa --help` still lists every command, those of the scenario plug-ins included
    from corwa_crown.commands import REGISTRY
    listing = p.stdout.split("usage: corwa verify")[0]
    for name in REGISTRY:
        assert name in listing, (name, listing)
    assert "band-certify" in REGISTRY


def test_verify_options_still_parsed_after_lazy_parser():
    """Only the named command's options are built: they must still all be there."""
    from corwa_crown.cli import build_parser
    args = build_parser(only="verify").parse_args(["verify", "a.onnx", "b.vnnlib", "--timeout", "3",
                                                   "--max-boxes", "7", "--threads", "1"])
    assert (args.command, args.timeout, args.max_boxes, args.threads) == ("verify", 3.0, 7, 1)
