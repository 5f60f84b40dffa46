"""``--backend ray`` on a real two-node Ray cluster on this machine (docs/scale_out.md,
docs/reliability.md "Scale-out"): a head and a worker node, each started with ``ray start`` as its
own processes with its own temporary folder, on loopback; the sweep's driver is a subprocess of
``recipes/benchmark.py``. Jobs run on both nodes (Ray's node ids, in ``ray_jobs.json``); a driver
killed with SIGKILL restarts and redoes only the missing jobs; the worker node's raylet killed
mid-sweep leaves the sweep to finish on the head. Every results.json is byte-identical to the
local backend's. Every process started here is ended here, by its PID (its process group).

A cut-down CartPole sweep (31 jobs of about a second): about 2 minutes on 2 busy cores."""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import pytest

from droid_rl import protocol
from droid_rl.protocol import cache

ROOT = Path(__file__).resolve().parents[1]
RAY = Path(sys.executable).with_name("ray")

pytestmark = [
    pytest.mark.slow,  # a two-node Ray cluster and a sweep on it: minutes
    pytest.mark.xdist_group("ray"),  # one Ray at a time (tests/conftest.py)
    pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc"),
    pytest.mark.skipif(not RAY.exists(), reason="no ray command beside this Python"),
]

# CartPole only, one seed, experiment 3 included, no anchors and none of the pieces beyond the
# paper: 1 data job, 4 methods, 24 CQL runs and 2 reference rows, long enough (about a second each) that both nodes get some and a kill lands
# between jobs; the CQL runs one task each (--cql-stack 1), so that there are many tasks to spread
# (stacked groups as Ray tasks: tests/test_benchmark_backends.py)
REDUCED = ["--domains", "cartpole", "--seeds", "0", "--no-progress", "--cql-stack", "1",
           "--cartpole-train", "8", "--cartpole-heldout", "8", "--cartpole-max-steps", "30",
           "--cartpole-iterations", "60", "--cartpole-cql-iterations", "60",
           "--permutations", "149", "--no-anchors", "--no-shaping-recovery", "--no-q-reward-row",
           "--no-exp4"]
N_JOBS = 31


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def children(pid: int) -> list[tuple[int, str]]:
    """Every descendant process of ``pid`` as ``(pid, command name)``, from /proc."""
    parent_of, name_of = {}, {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            name = stat[stat.index("(") + 1:stat.rindex(")")]
            parent_of[int(entry.name)] = int(stat[stat.rindex(")") + 2:].split()[1])
            name_of[int(entry.name)] = name
    out, frontier = [], [pid]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in parent_of.items() if pp == p]
        out += [(c, name_of[c]) for c in kids]
        frontier += kids
    return out


class Cluster:
    """A Ray head and one worker node, 1 CPU each, on loopback. Ray turns ``127.0.0.1`` given as
    ``--node-ip-address`` into the machine's network address, so the nodes take ``127.0.0.2``,
    another loopback address; the head's GCS is reached at ``127.0.0.1:port``. Each node is one
    ``ray start --block`` process leading its own process group, which holds every process Ray
    starts for that node (GCS, raylet, workers): :meth:`stop` ends the groups by those PIDs."""

    def __init__(self):
        self.root = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))  # Ray's socket paths: short
        self.port = free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.procs: dict[str, subprocess.Popen] = {}
        # recent Ray (2.61 here) wants one token on every node and the driver (docs/scale_out.md);
        # this cluster's own, in its folder, so that neither ~/.ray nor an earlier test's is used
        token = self.root / "auth_token"
        token.write_text(secrets.token_hex(32))
        self.env = {"RAY_AUTH_TOKEN_PATH": str(token)}

    def start_node(self, name: str, *args: str) -> None:
        env = {**os.environ, **self.env, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1",
               "RAY_USAGE_STATS_ENABLED": "0"}
        log = self.root / f"{name}.log"
        self.procs[name] = subprocess.Popen(
            [str(RAY), "start", *args, "--num-cpus", "1", "--node-ip-address", "127.0.0.2",
             "--temp-dir", str(self.root / name), "--disable-usage-stats", "--block"],
            stdout=log.open("w"), stderr=subprocess.STDOUT, env=env, cwd=ROOT,
            start_new_session=True)
        deadline = time.monotonic() + 90
        while "Ray runtime started" not in log.read_text():
            if self.procs[name].poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"ray start {name} failed:\n{log.read_text()[-3000:]}")
            time.sleep(0.3)

    def start(self) -> Cluster:
        # a lost node is declared dead about 1.5 s after its raylet stops answering (Ray's default:
        # about 15 s), so that the rest of a short sweep outlasts it
        health = json.dumps({"health_check_period_ms": 500, "health_check_failure_threshold": 3})
        self.start_node("head", "--head", "--port", str(self.port), "--include-dashboard", "false",
                        "--system-config", health)
        self.start_node("worker", "--address", self.address)
        return self

    def running_on_worker(self) -> int:
        """How many jobs run on the worker node now: its worker processes whose title Ray set to
        the task's function, ``_ray_job`` or ``_ray_cql_group`` (``ray::IDLE`` between tasks)."""
        n = 0
        for pid, _ in children(self.procs["worker"].pid):
            try:
                title = Path(f"/proc/{pid}/cmdline").read_bytes()
            except OSError:
                continue
            n += title.startswith((b"ray::_ray_job", b"ray::_ray_cql_group"))
        return n

    def kill_worker_raylet(self) -> int:
        (pid,) = [p for p, name in children(self.procs["worker"].pid) if name == "raylet"]
        os.kill(pid, signal.SIGKILL)
        return pid

    def stop(self) -> None:
        for proc in self.procs.values():
            for sig in (signal.SIGTERM, signal.SIGKILL):
                try:
                    os.killpg(proc.pid, sig)  # its group: the node's every process
                except ProcessLookupError:
                    break
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    continue
                time.sleep(0.5)  # the group's other members follow their leader
        shutil.rmtree(self.root, ignore_errors=True)


@pytest.fixture(scope="module")
def cluster():
    c = Cluster()
    try:
        yield c.start()
    finally:
        c.stop()


@pytest.fixture(scope="module")
def local_results(tmp_path_factory) -> bytes:
    out = tmp_path_factory.mktemp("local")
    protocol.main(["--out", str(out), *REDUCED])
    return (out / "results.json").read_bytes()


def driver(cluster: Cluster, out: Path, cache_dir: Path | None = None) -> subprocess.Popen:
    """The sweep's driver, ``recipes/benchmark.py --backend ray --address ...``, as a process."""
    argv = [sys.executable, str(ROOT / "recipes" / "benchmark.py"), "--out", str(out),
            "--backend", "ray", "--address", cluster.address, *REDUCED]
    if cache_dir is not None:
        argv += ["--cache", str(cache_dir)]
    env = {**os.environ, **cluster.env, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(argv, env=env, cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=(out.parent / f"{out.name}.err").open("w"))


def reap(proc: subprocess.Popen) -> None:
    """Kill the driver if it still runs (a failed assertion must not leave it behind)."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def finish(proc: subprocess.Popen, timeout: float = 240) -> None:
    try:
        rc = proc.wait(timeout=timeout)
    finally:
        reap(proc)
    assert rc == 0, Path(proc.args[proc.args.index("--out") + 1] + ".err").read_text()[-3000:]


def wait_for_jobs(cache_dir: Path, n: int, proc: subprocess.Popen, timeout: float = 240) -> None:
    deadline = time.monotonic() + timeout
    while len(list(cache_dir.rglob("*.pt"))) < n:
        assert proc.poll() is None, "the sweep ended before the kill point"
        assert time.monotonic() < deadline, "no job files in time"
        time.sleep(0.1)


def ray_jobs(out: Path) -> dict:
    return json.loads((out / "ray_jobs.json").read_text())


def job_label(row: dict) -> str:
    who = [] if row["demonstrator"] is None else [str(row["demonstrator"])]
    return "-".join([row["kind"], row["name"], *who]) + "-"


def stored_labels(cache_dir: Path) -> set[str]:
    """The jobs with a job file, as their file names' label (without the key)."""
    return {p.name.rsplit("-", 1)[0] + "-" for p in cache_dir.rglob("*.pt")}


def per_node(doc: dict) -> list[int]:
    """How many jobs' results each node gave, the head first."""
    count = Counter(row["node"] for row in doc["jobs"])
    return [count[n] for n, _ in sorted(doc["nodes"].items(), key=lambda kv: not kv[1]["head"])]


def test_two_nodes_give_the_local_results(cluster, local_results, tmp_path):
    out = tmp_path / "ray"
    t = time.perf_counter()
    finish(driver(cluster, out))
    wall = time.perf_counter() - t
    assert (out / "results.json").read_bytes() == local_results
    doc = ray_jobs(out)
    assert len(doc["jobs"]) == N_JOBS
    heads = [n for n, info in doc["nodes"].items() if info["head"]]
    assert len(doc["nodes"]) == 2 and len(heads) == 1
    per_node = Counter(row["node"] for row in doc["jobs"])
    assert set(per_node) == set(doc["nodes"]), per_node  # both nodes ran jobs
    assert all(info["address"] == "127.0.0.2" for info in doc["nodes"].values())  # loopback
    print(f"\n[two nodes] jobs per node (head first) {per_node[heads[0]]}, "
          f"{sum(per_node.values()) - per_node[heads[0]]}; wall {wall:.1f} s")


def test_killed_driver_restarts_and_redoes_only_the_missing_jobs(cluster, local_results, tmp_path):
    cache_dir, out = tmp_path / "cache", tmp_path / "ray"
    t = time.perf_counter()
    proc = driver(cluster, out, cache_dir)
    try:
        wait_for_jobs(cache_dir, 8, proc)
        os.kill(proc.pid, signal.SIGKILL)
        killed_after = time.perf_counter() - t
        assert proc.wait(timeout=30) == -signal.SIGKILL
    finally:
        reap(proc)
    assert not (out / "results.json").exists()
    time.sleep(2)  # Ray ends the dead driver's tasks; one may still finish its file meanwhile
    before = stored_labels(cache_dir)
    assert 8 <= len(before) < N_JOBS - 1
    t = time.perf_counter()
    finish(driver(cluster, out, cache_dir))
    wall = time.perf_counter() - t
    assert (out / "results.json").read_bytes() == local_results
    doc = ray_jobs(out)
    rows = doc["jobs"]
    cached = {job_label(r) for r in rows if r["cached"]}
    # every job with a file at the restart was read back; only the others ran
    assert cached == before
    ran = [r for r in rows if not r["cached"]]
    assert len(ran) == N_JOBS - len(before)
    print(f"\n[driver killed] SIGKILL after {killed_after:.1f} s with {len(before)} job files, "
          f"{len(ran)} jobs run after the restart (data job included); jobs per node (head first) "
          f"{per_node(doc)}; restart wall {wall:.1f} s")


def test_worker_node_lost_mid_sweep_finishes_on_the_head(cluster, local_results, tmp_path):
    """Last in this module: the worker node is gone afterwards."""
    cache_dir, out = tmp_path / "cache", tmp_path / "ray"
    t = time.perf_counter()
    proc = driver(cluster, out, cache_dir)
    try:
        wait_for_jobs(cache_dir, 6, proc)
        deadline = time.monotonic() + 120
        while not (running := cluster.running_on_worker()):  # kill it with a job in flight
            assert proc.poll() is None and time.monotonic() < deadline, "no job on the worker"
            time.sleep(0.05)
        cluster.kill_worker_raylet()
        kill_at, killed_after = len(list(cache_dir.rglob("*.pt"))), time.perf_counter() - t
        finish(proc)
    finally:
        reap(proc)
    wall = time.perf_counter() - t
    assert (out / "results.json").read_bytes() == local_results
    doc = ray_jobs(out)
    (head,) = [n for n, info in doc["nodes"].items() if info["head"]]
    (worker,) = [n for n, info in doc["nodes"].items() if not info["head"]]
    assert not doc["nodes"][worker]["alive"]
    per_node = Counter(row["node"] for row in doc["jobs"])
    assert per_node[head] + per_node[worker] == N_JOBS
    cached = sum(r["cached"] for r in doc["jobs"])
    print(f"\n[node lost] raylet killed after {killed_after:.1f} s with {kill_at} job files and "
          f"{running} job(s) running on the worker; "
          f"final results from head "
          f"{per_node[head]}, worker {per_node[worker]}; {cached} jobs read back from their job "
          f"files by a rerun on the head; wall {wall:.1f} s")
    # every job file written is whole
    for path in cache_dir.rglob("*.pt"):
        assert cache.load_checkpoint(path)["job"]
