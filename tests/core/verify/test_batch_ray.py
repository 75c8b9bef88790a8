"""Acceptance of `corwa batch --backend ray --address`: a real two-node Ray cluster
(`ray start` processes on loopback addresses), the reduced ACAS Xu batch on it, one
Ray worker killed with SIGKILL while it runs an instance; every instance must get
exactly one row with the verdict of a process-pool run, and no Ray process may be
left afterwards.

Addresses: Ray rewrites 127.0.0.1 to the machine's routable IP unless it runs in
single-machine mode, which in turn refuses a second `ray start` node; so the head
is 127.0.0.2 and the second node 127.0.0.3 (both loopback on Linux).
Teardown stops this test's own processes by pid (the `ray start --block` parents,
then every descendant recorded during the run), not `ray stop`, which would end
every Ray process on the machine, other users' included.
"""
import csv
import importlib.util
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

from corwa_crown.verify.batch import run_batch

REPO = Path(__file__).resolve().parents[3]
CANDIDATES = [Path(os.environ["CORWA_SHARED"]) / "benchmarks" / "acasxu"] if os.environ.get("CORWA_SHARED") else []
CANDIDATES += [REPO.parent / "shared" / "benchmarks" / "acasxu", REPO / "shared" / "benchmarks" / "acasxu"]
ROOT = next((c for c in CANDIDATES if (c / "expected.csv").is_file()), None)
HEAD_IP, NODE_IP = "127.0.0.2", "127.0.0.3"

pytestmark = [
    pytest.mark.skipif(importlib.util.find_spec("ray") is None,
                       reason="ray not installed (tools/install.sh installs corwa-crown[ray])"),
    pytest.mark.skipif(ROOT is None, reason=f"ACAS Xu benchmark not found (looked in {[str(c) for c in CANDIDATES]})"),
]

# (network, property): both verdicts, a few seconds each; the full list is tests/core/verify/test_acasxu.py's
FAST = [("1_1", 1), ("3_1", 3), ("4_5", 4), ("2_1", 2), ("3_5", 2)]
FULL = [("1_1", 1), ("2_3", 1), ("3_1", 3), ("4_5", 4), ("4_5", 10),
        ("2_1", 2), ("3_5", 2), ("5_3", 2), ("2_9", 8), ("1_7", 3)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("", 0))
        return s.getsockname()[1]


def _children() -> dict:
    """pid -> (ppid, state, cmdline) of every process."""
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
            cmd = Path(f"/proc/{d}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
        except OSError:
            continue
        rest = stat[stat.rfind(")") + 2:].split()
        out[int(d)] = (int(rest[1]), rest[0], cmd)
    return out


def _descendants(roots) -> dict:
    procs = _children()
    found, frontier = {}, set(roots)
    while frontier:
        nxt = set()
        for pid, (ppid, state, cmd) in procs.items():
            if ppid in frontier and pid not in found:
                found[pid] = cmd
                nxt.add(pid)
        frontier = nxt
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return state[state.rfind(")") + 2] != "Z"


class Cluster:
    """Two `ray start --block` nodes; every process they start is remembered for teardown."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.port = _free_port()
        self.address = f"{HEAD_IP}:{self.port}"
        # Token authentication on, with this cluster's own token: a ~/.ray/auth_token left by
        # an earlier local Ray would otherwise switch it on for the head only.
        self.env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "PYTHONPATH": str(REPO),
                    "OMP_NUM_THREADS": "1", "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": secrets.token_hex(32)}
        for var in ("RAY_ADDRESS", "RAY_AUTH_TOKEN_PATH", "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"):
            self.env.pop(var, None)
        self.roots, self.seen = [], {}
        common = ["--block", "--num-cpus", "1", "--object-store-memory", str(80 * 1024 * 1024),
                  "--disable-usage-stats", "--temp-dir", str(tmp / "ray")]
        try:
            self._start(["--head", "--node-ip-address", HEAD_IP, "--port", str(self.port),
                         "--include-dashboard", "false"] + common, "head")
            self._wait_started("head")
            self._start(["--address", self.address, "--node-ip-address", NODE_IP] + common, "node")
            self._wait_started("node")
        except BaseException:
            self.stop()
            raise

    def _start(self, args, name):
        log = open(self.tmp / f"{name}.log", "w")
        p = subprocess.Popen([sys.executable, "-m", "ray.scripts.scripts", "start", *args], env=self.env,
                             stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.roots.append(p)

    def _wait_started(self, name, limit=120):
        deadline = time.time() + limit
        log = self.tmp / f"{name}.log"
        while time.time() < deadline:
            text = log.read_text()
            if "Ray runtime started" in text:
                self.track()
                return
            if self.roots[-1].poll() is not None:
                break
            time.sleep(0.2)
        raise AssertionError(f"ray start ({name}) did not start:\n{log.read_text()[-3000:]}")

    def track(self) -> dict:
        self.seen.update(_descendants([p.pid for p in self.roots]))
        return self.seen

    def busy_workers(self):
        """Ray workers of this cluster that are running one of our tasks right now."""
        return [pid for pid, cmd in _descendants([p.pid for p in self.roots]).items()
                if cmd.startswith("ray::_ray_task") and _alive(pid)]

    def stop(self):
        self.track()
        for p in self.roots:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)  # `ray start --block` stops its node's processes
        for p in self.roots:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        deadline = time.time() + 15
        while time.time() < deadline and any(_alive(pid) for pid in self.seen):
            time.sleep(0.2)
        for pid in self.seen:
            if _alive(pid):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass


def _instances(tmp: Path, subset) -> Path:
    rows = [(f"onnx/ACASXU_run2a_{n}_batch_2000.onnx", f"vnnlib/prop_{p}.vnnlib") for n, p in subset]
    inst = tmp / "instances.csv"
    inst.write_text("".join(f"{a},{b},116\n" for a, b in rows))
    return inst


def _rows(path: Path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _acceptance(subset):
    tmp = Path(tempfile.mkdtemp(prefix="c18_", dir="/tmp"))  # short: Ray's socket paths must fit 107 bytes
    inst = _instances(tmp, subset)
    pool = tmp / "pool.csv"
    t0 = time.monotonic()
    run_batch(inst, ROOT, pool, workers=2, show_progress=False)
    t_pool = time.monotonic() - t0
    want = {(r["onnx"], r["vnnlib"]): r["result"] for r in _rows(pool)}
    assert len(want) == len(subset) and set(want.values()) == {"sat", "unsat"}

    t0 = time.monotonic()
    cluster = Cluster(tmp)
    t_start, t0 = time.monotonic() - t0, time.monotonic()
    killed = None
    driver = None
    try:
        res = tmp / "ray.csv"
        driver = subprocess.Popen(
            [sys.executable, "-m", "corwa_crown.cli", "batch", str(inst), "--root", str(ROOT), "--results", str(res),
             "--backend", "ray", "--address", cluster.address, "--no-progress", "--cex-dir", str(tmp / "cex")],
            cwd=REPO, env=cluster.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.time() + 240
        while killed is None and driver.poll() is None and time.time() < deadline:
            cluster.track()
            busy = cluster.busy_workers()
            # after the first row, so the worker is inside verification rather than set-up
            if busy and res.exists() and len(_rows(res)) >= 1:
                killed = busy[0]
                os.kill(killed, signal.SIGKILL)
            time.sleep(0.05)
        while driver.poll() is None and time.time() < deadline:
            cluster.track()
            time.sleep(0.2)
        out, err = driver.communicate(timeout=max(1, deadline - time.time()))
        assert driver.returncode == 0, err[-3000:]
        t_ray = time.monotonic() - t0
    finally:
        if driver is not None and driver.poll() is None:
            driver.kill()
            driver.wait()
        cluster.stop()
    print(f"process pool {t_pool:.1f} s, two-node cluster start {t_start:.1f} s, "
          f"ray batch {t_ray:.1f} s (killed worker pid {killed})")
    assert killed is not None, "no Ray worker was running an instance after the first row: nothing was killed"
    rows = _rows(res)
    keys = [(r["onnx"], r["vnnlib"]) for r in rows]
    assert sorted(keys) == sorted(want), "every instance exactly once"
    got = {(r["onnx"], r["vnnlib"]): r["result"] for r in rows}
    assert got == want, {k: (got[k], want[k]) for k in want if got[k] != want[k]}
    for r in rows:
        if r["result"] == "sat":  # written by the driver, beside the results
            assert Path(r["counterexample_file"]).read_text().startswith("sat\n((X_0 ")
    left = [pid for pid in cluster.seen if _alive(pid)]
    assert not left, {pid: cluster.seen[pid] for pid in left}
    stray = [pid for pid, (_, st, cmd) in _children().items() if str(tmp) in cmd and st != "Z"]
    assert not stray, stray
    assert all(p.poll() is not None for p in cluster.roots)


def test_ray_cluster_batch_survives_a_killed_worker():
    _acceptance(FAST)


@pytest.mark.slow
def test_ray_cluster_batch_survives_a_killed_worker_full_subset():
    _acceptance(FULL)
