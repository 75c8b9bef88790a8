"""Wall-clock caps that hold on a loaded machine, and work budgets that do not depend
on it.

* every phase (load, falsification, branch-and-bound, confirmation) stops at the
  deadline: ``corwa verify --timeout T`` on instances that cannot finish returns
  within T + 2 s measured from outside the process, also with both cores busy;
* ``BabConfig.max_boxes`` gives the same verdict, box count and certified fraction
  with the other core busy as on a quiet machine, never bounds past the budget, and
  says which limit ended the search (``stopped_by``);
* one torch thread by default in the Python API, restored afterwards.
"""
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from corwa_crown.spec import Case, Spec, Term
from corwa_crown.verify.api import VerifyConfig, Verifier, verify
from corwa_crown.verify.attack import pgd_minimize, sample_starts
from corwa_crown.verify.bab import BabConfig
from corwa_crown.verify.confirm import Confirmer
from corwa_crown.verify.deadline import Deadline, DeadlineExceeded

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _deadline_instances import slow_bab, write_instance  # noqa: E402

REPO = Path(__file__).resolve().parents[3]
PHASES = ["load", "falsification", "branch-and-bound"]


def _burners(n):
    """n CPU-burning processes (one per core); the caller must kill them."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def _kill(procs):
    for p in procs:
        p.kill()
    for p in procs:
        p.wait()


@pytest.fixture(scope="module")
def slow_instances(tmp_path_factory):
    d = tmp_path_factory.mktemp("slow")
    torch.set_num_threads(1)
    out = {k: write_instance(k, d) for k in PHASES}
    # a narrower wide network for the short timeout: its load must fit in a few seconds
    # of a loaded machine, its 131,072 probe samples must not
    (d / "narrow").mkdir()
    out["falsification-short"] = write_instance("falsification", d / "narrow", width=1024)
    return out


def _verify_cli(onnx_path, spec_path, timeout, pythonpath_front=(), extra=()):
    """Run ``corwa verify`` as a new process; (seconds from launch to exit, stdout).
    The clock starts before the process is spawned, as VNN-COMP's does: interpreter
    start-up and every import count.  pythonpath_front: folders searched first."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(f) for f in pythonpath_front] + [str(REPO)]))
    t = time.monotonic()
    p = subprocess.run([sys.executable, "-m", "corwa_crown.cli", "verify", str(onnx_path),
                        str(spec_path), "--timeout", str(timeout), "--no-progress", *extra],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    return time.monotonic() - t, p


def test_load_phase_stops_at_a_short_timeout(slow_instances):
    """A fresh ``corwa verify`` process: interpreter start-up, imports and the bounder
    build of a 3000-layer graph (~40 s) all count against the timeout."""
    T = 5
    elapsed, p = _verify_cli(*slow_instances["load"], timeout=T)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.startswith("timeout"), p.stdout
    assert "timeout during load" in p.stdout and "wall-clock cap" in p.stdout, p.stdout
    assert elapsed < T + 2, (elapsed, p.stdout)


@pytest.mark.parametrize("phase", ["falsification", "branch-and-bound"])
def test_search_phases_stop_at_a_short_timeout(slow_instances, phase):
    """In-process (imports done; a fresh process spends seconds of a loaded machine on
    ``import torch`` alone, see the slow test for the whole command)."""
    from corwa_crown.verify.instance import verify_files
    T = 3.0
    inst = slow_instances["falsification-short" if phase == "falsification" else phase]
    t = time.monotonic()
    res = verify_files(str(inst[0]), str(inst[1]), T, verifier=Verifier())
    elapsed = time.monotonic() - t
    assert res.verdict == "timeout" and res.stopped_by == "wall_cap", res.summary()
    assert f"timeout during {phase}" in res.message, res.message
    assert elapsed < T + 1.5, (elapsed, res.summary())


@pytest.mark.slow
@pytest.mark.parametrize("phase", ["start-up"] + PHASES)
def test_timeout_10_within_12_s_with_both_cores_busy(slow_instances, phase, tmp_path):
    """The acceptance check of issue 17: two CPU burners, ``--timeout 10``, < 12 s from
    the launch of the process.  start-up: the heavy imports themselves outlast the
    timeout (a stand-in ``torch`` that sleeps 60 s on import, first on PYTHONPATH)."""
    front = ()
    if phase == "start-up":
        (tmp_path / "torch").mkdir()
        (tmp_path / "torch" / "__init__.py").write_text("import time\ntime.sleep(60)\n")
        front = (tmp_path,)
    burners = _burners(2)
    try:
        time.sleep(0.5)
        # the falsification instance is sized for the API's 131,072 probe samples (the
        # command line's default is smaller)
        extra = ("--probe-samples", "131072") if phase == "falsification" else ()
        elapsed, p = _verify_cli(*slow_instances["load" if phase == "start-up" else phase], timeout=10,
                                 pythonpath_front=front, extra=extra)
        # for the failure message: what interpreter start-up + `import torch` alone cost now
        t = time.monotonic()
        subprocess.run([sys.executable, "-c", "import torch"], check=True, timeout=120)
        import_torch_s = time.monotonic() - t
    finally:
        _kill(burners)
    assert p.returncode == 0, p.stderr[-2000:]
    # On a machine loaded beyond the two burners, interpreter start-up and `import torch`
    # alone can exceed 10 s: then the run says "timeout during start-up" (still on time).
    assert p.stdout.startswith("timeout"), p.stdout
    assert (f"timeout during {phase}" in p.stdout or "timeout during start-up" in p.stdout), p.stdout
    assert elapsed < 12.0, (elapsed, p.stdout, "load average", os.getloadavg(),
                            "python -c 'import torch' took", import_torch_s)


# -- deadline hooks of each phase (in-process, no waiting) ------------------------
def test_expired_deadline_stops_sampling_pgd_and_confirmation():
    dl = Deadline(time.monotonic() - 1.0)
    lo, hi = -torch.ones(1, 2), torch.ones(1, 2)
    fn = lambda x: x.sum(dim=1)  # noqa: E731
    with pytest.raises(DeadlineExceeded):
        sample_starts(fn, lo, hi, 1000, 4, deadline=dl)
    with pytest.raises(DeadlineExceeded):
        pgd_minimize(fn, lo, hi, steps=5, deadline=dl)
    net = torch.nn.Linear(2, 1)
    case = Spec.all_nonnegative(-np.ones(2), np.ones(2), 1).cases[0]
    with pytest.raises(DeadlineExceeded) as e:
        Confirmer(net).confirm(case, np.zeros((3, 2)), deadline=dl)
    assert e.value.phase == "confirmation"


def test_sampling_chunk_does_not_change_the_samples():
    """The deadline-friendly chunking must leave falsification results unchanged."""
    net = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    fn = lambda x: net(x)[:, 0]  # noqa: E731
    lo, hi = -torch.ones(1, 3), torch.ones(1, 3)
    with torch.no_grad():
        a = sample_starts(fn, lo, hi, 20000, 16, seed=5, chunk=64)
        b = sample_starts(fn, lo, hi, 20000, 16, seed=5, chunk=65536)
    assert torch.equal(a[1].sort().values, b[1].sort().values)


def test_api_timeout_is_reported_as_wall_cap():
    net, n = slow_bab()
    spec = Spec.all_nonnegative(-np.ones(n), np.ones(n), 1)
    t = time.monotonic()
    res = verify(net, spec, timeout=1.0, config=VerifyConfig(bab=BabConfig(max_boxes=10 ** 9)))
    assert time.monotonic() - t < 1.0 + 1.0
    assert res.verdict == "timeout" and res.stopped_by == "wall_cap"
    assert "wall-clock cap" in res.message
    assert 0.0 <= res.certified_fraction < 1.0


# -- work budgets -------------------------------------------------------------------
def _key(res):
    return (res.verdict, res.boxes, res.search_boxes, res.certified_fraction,
            res.min_lower_bound, res.stopped_by, res.message)


@pytest.mark.parametrize("branching", ["smart", "fsb"])
def test_budget_gives_the_same_result_quiet_and_busy(branching):
    net, n = slow_bab()
    spec = Spec.all_nonnegative(-np.ones(n), np.ones(n), 1)
    cfg = VerifyConfig(bab=BabConfig(max_boxes=3000, branching=branching, max_multi_split=2))
    quiet = verify(net, spec, timeout=600, config=cfg)
    burners = _burners(1)
    try:
        busy = verify(net, spec, timeout=600, config=cfg)
    finally:
        _kill(burners)
    assert quiet.verdict == "unknown" and quiet.stopped_by == "budget", quiet.summary()
    assert quiet.search_boxes <= 3000 and quiet.search_boxes > 3000 - 512
    assert "budget" in quiet.message
    assert _key(quiet) == _key(busy)


def _tanh(n_in, seed, shift):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(n_in, 16), torch.nn.Tanh(), torch.nn.Linear(16, 1))
    with torch.no_grad():
        net[-1].bias += shift
    return net


def test_budget_large_enough_certifies_and_small_budget_stops():
    net = _tanh(3, 0, 0.0)
    lo, hi = -np.ones(3), np.ones(3)
    _, fm = pgd_minimize(lambda z: net(z)[:, 0], torch.as_tensor(lo, dtype=torch.float32)[None],
                         torch.as_tensor(hi, dtype=torch.float32)[None], steps=100, restarts=64)
    with torch.no_grad():
        net[-1].bias += 0.05 - float(fm)
    spec = Spec.all_nonnegative(lo, hi, 1)
    free = verify(net, spec, timeout=120)
    assert free.verdict == "unsat" and free.stopped_by is None
    assert free.search_boxes > 1
    enough = verify(net, spec, timeout=120,
                    config=VerifyConfig(bab=BabConfig(max_boxes=free.search_boxes)))
    assert enough.verdict == "unsat" and enough.search_boxes == free.search_boxes
    tight = verify(net, spec, timeout=120, config=VerifyConfig(bab=BabConfig(max_boxes=1)))
    assert tight.verdict == "unknown" and tight.stopped_by == "budget" and tight.search_boxes == 1


def test_budget_is_shared_by_the_cases_of_a_query():
    net, n = slow_bab()
    y_le_0 = Term(np.eye(1), np.zeros(1))   # the violation: y <= 0
    half = [Case(np.r_[-1.0, -np.ones(n - 1)], np.r_[0.0, np.ones(n - 1)], [y_le_0]),
            Case(np.r_[0.0, -np.ones(n - 1)], np.r_[1.0, np.ones(n - 1)], [y_le_0])]
    spec = Spec(n, 1, half)
    res = verify(net, spec, timeout=600, config=VerifyConfig(bab=BabConfig(max_boxes=700)))
    assert res.verdict == "unknown" and res.stopped_by == "budget"
    assert res.search_boxes <= 700


def test_known_sat_is_never_unsat_under_a_budget():
    net = _tanh(3, 1, 0.0)
    lo, hi = -np.ones(3), np.ones(3)
    x = torch.as_tensor(lo) + torch.rand(200_000, 3, dtype=torch.float64) * 2
    with torch.no_grad():
        m = net.double()(x)[:, 0].min().item()
        net.float()
        net[-1].bias += -m - 1e-3  # a small violating region
    spec = Spec.all_nonnegative(lo, hi, 1)
    for mb in (1, 50, 5000):
        res = verify(net, spec, timeout=120, config=VerifyConfig(bab=BabConfig(max_boxes=mb)))
        assert res.verdict in ("sat", "unknown"), (mb, res.summary())
        if res.verdict == "sat":
            cx = res.counterexample
            assert spec.is_violation(cx.x[None], cx.y[None])[0]


def test_max_boxes_must_be_positive():
    with pytest.raises(ValueError):
        BabConfig(max_boxes=0)


# -- threads -------------------------------------------------------------------------
class _ThreadSpy(torch.nn.Module):
    seen = []  # class attribute: shared by the verifier's deep copies of the module

    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(2, 1)

    def forward(self, x):
        if not torch.jit.is_tracing():
            _ThreadSpy.seen.append(torch.get_num_threads())
        return self.lin(x) * 0 + 1.0


@pytest.mark.parametrize("threads, expect", [(None, 1), (2, 2)])
def test_verify_runs_with_one_thread_by_default_and_restores(threads, expect):
    old = torch.get_num_threads()
    torch.set_num_threads(3)
    _ThreadSpy.seen.clear()
    try:
        spec = Spec.all_nonnegative(-np.ones(2), np.ones(2), 1)
        cfg = VerifyConfig(threads=threads, probe_samples=64, attack_restarts=2, attack_steps=2)
        res = verify(_ThreadSpy(), spec, timeout=30, config=cfg)
        assert res.verdict == "unsat"
        assert _ThreadSpy.seen and set(_ThreadSpy.seen) == {expect}
        assert res.settings["threads"] == expect
        assert torch.get_num_threads() == 3   # the caller's setting is back
    finally:
        torch.set_num_threads(old)


def test_batch_worker_sets_threads_before_loading():
    from corwa_crown.verify import batch
    old = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        batch._worker_init(1, {"max_boxes": 100})
        assert torch.get_num_threads() == 1
        assert batch._VERIFIER.config.threads == 1
        assert batch._VERIFIER.config.bab.max_boxes == 100
    finally:
        batch._VERIFIER = None
        torch.set_num_threads(old)


def test_max_boxes_on_the_command_line(slow_instances, tmp_path):
    """``corwa verify --max-boxes`` and ``corwa batch --max-boxes``: a spent budget is an
    ``unknown`` that says so (the VNN-COMP --timeout stays the wall-clock cap)."""
    onnx_path, spec_path = slow_instances["branch-and-bound"]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    p = subprocess.run([sys.executable, "-m", "corwa_crown.cli", "verify", str(onnx_path), str(spec_path),
                        "--timeout", "300", "--max-boxes", "300", "--no-progress"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert p.stdout.startswith("unknown") and "box budget of 300" in p.stdout, p.stdout
    boxes = int(p.stdout.split("boxes=")[1].split()[0])
    assert 0 < boxes <= 300 + 512  # search boxes <= 300, plus float64 re-checks at most
    csv_path = tmp_path / "instances.csv"
    csv_path.write_text(f"{onnx_path.name},{spec_path.name},300\n")
    res = tmp_path / "results.csv"
    p = subprocess.run([sys.executable, "-m", "corwa_crown.cli", "batch", str(csv_path),
                        "--root", str(onnx_path.parent), "--results", str(res), "--workers", "1",
                        "--max-boxes", "300", "--no-progress"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    import csv
    rows = list(csv.DictReader(open(res)))
    assert rows[0]["result"] == "unknown" and "box budget of 300" in rows[0]["message"], rows


class _Sleepy(torch.nn.Module):
    """A network whose big batches take 60 s each: only the hard stop can end that."""

    def __init__(self):
        super().__init__()
        self.lin = torch.nn.Linear(2, 1)

    def forward(self, x):
        if x.shape[0] > 100 and not torch.jit.is_tracing():
            time.sleep(60)
        return self.lin(x) * 0 + 1.0


def test_api_hard_stop_ends_a_step_that_runs_long():
    spec = Spec.all_nonnegative(-np.ones(2), np.ones(2), 1)
    t = time.monotonic()
    res = verify(_Sleepy(), spec, timeout=1.0)
    elapsed = time.monotonic() - t
    assert res.verdict == "timeout" and res.stopped_by == "wall_cap", res.summary()
    assert "timeout during falsification (hard stop)" in res.message, res.message
    assert elapsed < 1.0 + 1.5, elapsed
    import signal
    assert signal.getsignal(signal.SIGALRM) == signal.SIG_DFL  # the caller's handler is back


def test_infinite_timeout_arms_no_alarm():
    import signal
    net = torch.nn.Sequential(torch.nn.Linear(2, 1))
    with torch.no_grad():
        net[0].weight.zero_()
        net[0].bias.fill_(1.0)
    res = verify(net, Spec.all_nonnegative(-np.ones(2), np.ones(2), 1), timeout=float("inf"))
    assert res.verdict == "unsat" and res.stopped_by is None
    assert signal.getsignal(signal.SIGALRM) == signal.SIG_DFL
