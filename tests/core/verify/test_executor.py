"""verify/executor.py: every job's outcome exactly once, a worker killed mid-job costs
that job one attempt (process pool and Ray alike), a job that always kills its worker
becomes a JobFailed, and `corwa batch --backend ray` without Ray exits 2 with the fix."""
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

import _executor_jobs as jobs
from corwa_crown.verify.executor import (BackendUnavailable, JobFailed, ProcessExecutor, SerialExecutor,
                                         make_executor)

REPO = Path(__file__).resolve().parents[3]
HAVE_RAY = importlib.util.find_spec("ray") is not None


def _collect(ex, fn, items):
    out = list(ex.imap_unordered(fn, items))
    idx = [i for i, _ in out]
    assert sorted(idx) == list(range(len(items))), "every job exactly once"
    return dict(out)


def test_make_executor_kinds():
    assert isinstance(make_executor("process", 1), SerialExecutor)
    assert isinstance(make_executor("process", 2), ProcessExecutor)
    with pytest.raises(ValueError, match="unknown executor kind"):
        make_executor("threads", 2)
    with pytest.raises(ValueError, match="Ray backend only"):
        make_executor("process", 2, address="auto")


def test_serial_executor_runs_init_once_and_reports_raises():
    with make_executor("process", 1, init=jobs.remember_init, initargs=("serial",)) as ex:
        got = _collect(ex, jobs.report_init, range(3))
        assert set(got.values()) == {("serial", jobs._STATE["inits"])}
        bad = _collect(ex, jobs.raise_value_error, ["x"])
    assert isinstance(bad[0], JobFailed) and "ValueError: bad job x" in bad[0].reason


def test_process_pool_reschedules_a_killed_worker(tmp_path):
    items = [(v, str(tmp_path)) for v in range(8)]
    with make_executor("process", 2, init=jobs.remember_init, initargs=("pool",)) as ex:
        got = _collect(ex, jobs.die_once, items)
        assert got == {i: v * v for i, (v, _) in enumerate(items)}  # 0, 3, 6 died once and were redone
        assert sorted(p.name for p in tmp_path.iterdir()) == ["0.started", "3.started", "6.started"]
        inits = _collect(ex, jobs.report_init, range(4))
        assert all(tag == "pool" for tag, _ in inits.values())  # replacement processes ran init too
        bad = _collect(ex, jobs.raise_value_error, [1, 2])
        assert all(isinstance(b, JobFailed) and b.attempts == 1 for b in bad.values())
    assert ex._slots == []  # closed: no process left


def test_process_pool_gives_up_on_a_job_that_always_kills_its_worker():
    with ProcessExecutor(2, max_retries=1) as ex:
        got = _collect(ex, jobs.always_die, [0])
        assert isinstance(got[0], JobFailed) and got[0].attempts == 2
        assert "died 2 times" in got[0].reason
        assert _collect(ex, jobs.square, [4, 5]) == {0: 16, 1: 25}  # and the pool goes on


def test_batch_backend_ray_without_ray_exits_2(tmp_path):
    """Simulate a missing Ray: a `ray` package that fails to import, first on the path."""
    fake = tmp_path / "fake" / "ray"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("raise ImportError('No module named ray (simulated)')\n")
    inst = tmp_path / "instances.csv"
    inst.write_text("a.onnx,b.vnnlib,10\n")
    res = tmp_path / "out" / "results.csv"
    env = {**__import__("os").environ, "PYTHONPATH": f"{fake.parent}:{REPO}"}
    r = subprocess.run([sys.executable, "-m", "corwa_crown.cli", "batch", str(inst), "--results", str(res),
                        "--backend", "ray", "--no-progress"], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "pip install 'corwa-crown[ray]'" in r.stderr
    assert not res.exists()  # nothing written for a run that could not start
    r = subprocess.run([sys.executable, "-m", "corwa_crown.cli", "batch", str(inst), "--results", str(res),
                        "--address", "auto", "--no-progress"], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "--backend ray" in r.stderr


def test_ray_import_failure_is_backend_unavailable(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    with pytest.raises(BackendUnavailable, match=r"corwa-crown\[ray\]"):
        make_executor("ray", 2)


@pytest.mark.slow  # ~35 s: the fast suite's Ray retry check is tests/test_batch_ray.py on a real cluster
@pytest.mark.skipif(not HAVE_RAY, reason="ray not installed (tools/install.sh installs corwa-crown[ray])")
def test_ray_local_executor_retries_killed_workers(tmp_path, monkeypatch):
    # the local Ray's workers inherit this environment: let them import the job module
    monkeypatch.setenv("PYTHONPATH", f"{Path(__file__).parent}:{REPO}")
    items = [(v, str(tmp_path)) for v in range(6)]
    with make_executor("ray", 2, init=jobs.remember_init, initargs=("ray",), max_retries=2) as ex:
        got = _collect(ex, jobs.die_once, items)
        assert got == {i: v * v for i, (v, _) in enumerate(items)}
        assert sorted(p.name for p in tmp_path.iterdir()) == ["0.started", "3.started"]
        inits = _collect(ex, jobs.report_init, range(4))
        assert all(tag == "ray" for tag, _ in inits.values())
        bad = _collect(ex, jobs.raise_value_error, [7])
        assert isinstance(bad[0], JobFailed) and "ValueError: bad job 7" in bad[0].reason
        lost = _collect(ex, jobs.always_die, [0])
        assert isinstance(lost[0], JobFailed) and lost[0].attempts == 3, lost
    import ray
    assert not ray.is_initialized()  # the executor started this Ray and shut it down


def test_process_batch_reruns_the_instance_of_a_killed_worker(tmp_path):
    """run_batch on the pool: SIGKILL a worker process mid-instance; the batch finishes,
    every instance exactly once, the killed one rerun (not an error row)."""
    import multiprocessing as mp
    import os
    import signal
    import threading
    import time

    import numpy as np
    import torch
    from corwa_crown import Spec, export_onnx, write_vnnlib
    from corwa_crown.verify.batch import load_done, run_batch
    from test_batch import _net, _shifted

    lo, hi = -np.ones(5), np.ones(5)
    names = []
    for s in range(4):  # tanh nets with a tiny sampled margin: seconds of search each
        export_onnx(_shifted(_net(20 + s, 5, 48, torch.nn.Tanh), lo, hi, 1e-4), 5, tmp_path / f"t{s}.onnx")
        names.append(f"t{s}.onnx")
    write_vnnlib(Spec.all_nonnegative(lo, hi, 1), tmp_path / "p5.vnnlib")
    inst = tmp_path / "instances.csv"
    inst.write_text("".join(f"{n},p5.vnnlib,2\n" for n in names))
    res = tmp_path / "results.csv"
    killed = []

    def killer():
        deadline = time.time() + 120
        while time.time() < deadline and not killed:
            if res.exists() and len(load_done(res)) >= 1:
                kids = [p for p in mp.active_children() if p.is_alive()]
                if kids:
                    os.kill(kids[0].pid, signal.SIGKILL)
                    killed.append(kids[0].pid)
            time.sleep(0.05)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    run_batch(inst, tmp_path, res, workers=2, show_progress=False)
    th.join()
    assert killed, "no worker process was killed"
    with open(res) as fh:
        rows = list(__import__("csv").DictReader(fh))
    assert sorted(r["onnx"] for r in rows) == names  # each exactly once
    assert all(r["result"] != "error" for r in rows), rows  # the killed instance was rerun, not given up
    assert not [p for p in mp.active_children() if p.is_alive()]


@pytest.mark.skipif(not HAVE_RAY, reason="ray not installed (tools/install.sh installs corwa-crown[ray])")
def test_batch_ray_address_where_nothing_listens_exits_2(tmp_path):
    import socket
    with socket.socket() as s:  # a port that was free a moment ago: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    inst = tmp_path / "instances.csv"
    inst.write_text("a.onnx,b.vnnlib,10\n")
    r = subprocess.run([sys.executable, "-m", "corwa_crown.cli", "batch", str(inst), "--results",
                        str(tmp_path / "r.csv"), "--backend", "ray", "--address", f"127.0.0.1:{port}",
                        "--no-progress"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert f"no Ray cluster at 127.0.0.1:{port}" in r.stderr
    assert not (tmp_path / "r.csv").exists()
