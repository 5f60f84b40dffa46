"""One ``--cache`` folder shared by two sweeps at once, and damaged cache files
(docs/reliability.md, "Scale-out" and "The protocol's cache").

Cache files are written by :func:`droid_rl.checkpoint.atomic_write_bytes`: a temporary file named
after the writing process, fsync-ed, then ``os.replace``-d over the final name. A reader sees no
file or a whole one; two drivers that run the same job both write it, each whole, with the same
content but for the job's measured ``seconds``. No lock is taken.

Two tiny CartPole drivers (local backend) started together on overlapping units: about 30 s."""

from __future__ import annotations

import gzip
import json
import os
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import torch
from test_benchmark import TINY

from droid_rl import protocol
from droid_rl.checkpoint import load_checkpoint
from droid_rl.protocol import cache

# both tests read the shared cache that two benchmark drivers write at once (tens of seconds)
pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]
BASE = ["--domains", "cartpole", *TINY[2:]]  # TINY without its "--seeds 0"
A = ["--seeds", "0"]  # unit (cartpole, 0)
B = ["--seeds", "0", "1"]  # the same unit and (cartpole, 1)


def same(a, b, where="") -> None:
    """``a == b`` through dicts, lists and tensors, but for the measured run times."""
    assert type(a) is type(b), where
    if isinstance(a, dict):
        assert set(a) == set(b), where
        for k in a:
            if k not in ("seconds", "stage_seconds"):
                same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert a.dtype == b.dtype and torch.equal(a, b), where
    else:
        assert a == b, where


@pytest.fixture(scope="module")
def shared(tmp_path_factory):
    """Two drivers started together on one cache folder; returns that folder and both outputs,
    and the same two sweeps run one after another, each on its own cache."""
    root = tmp_path_factory.mktemp("shared")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    procs = {}
    t = time.perf_counter()
    try:
        for name, seeds in (("a", A), ("b", B)):
            procs[name] = subprocess.Popen(
                [sys.executable, str(ROOT / "recipes" / "benchmark.py"), "--out", str(root / name),
                 "--cache", str(root / "cache"), *BASE, *seeds],
                env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        errs = {name: p.communicate(timeout=300)[1] for name, p in procs.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    wall = time.perf_counter() - t
    for name, p in procs.items():
        assert p.returncode == 0, errs[name][-3000:]
    t = time.perf_counter()
    for name, seeds in (("a", A), ("b", B)):
        protocol.main(["--out", str(root / f"ref_{name}"), "--cache", str(root / f"ref_cache_{name}"),
                       *BASE, *seeds])
    read = {name: next(line for line in err.splitlines() if line.startswith("--cache: "))
            for name, err in errs.items()}
    print(f"\n[two drivers] together {wall:.1f} s, one after another {time.perf_counter() - t:.1f} s"
          f" (in this process); {read}")
    return root


def test_two_drivers_on_one_cache_give_the_results_of_one(shared):
    for name in ("a", "b"):
        assert (shared / name / "results.json").read_bytes() == \
            (shared / f"ref_{name}" / "results.json").read_bytes(), name
    files = sorted(p.relative_to(shared / "cache") for p in (shared / "cache").rglob("*") if p.is_file())
    # every job and unit of both sweeps once, no temporary file left behind
    assert files == sorted(p.relative_to(shared / "ref_cache_b")
                           for p in (shared / "ref_cache_b").rglob("*") if p.is_file())
    assert not [f for f in files if f.name.startswith(".tmp-")]
    with warnings.catch_warnings():
        warnings.simplefilter("error", cache.CacheWarning)
        for f in files:
            mine, ref = shared / "cache" / f, shared / "ref_cache_b" / f
            if f.suffix == ".pt":  # its checksum holds, and it holds what a lone sweep computed
                same(load_checkpoint(mine), load_checkpoint(ref), str(f))
            else:
                unit = json.loads(gzip.decompress(mine.read_bytes()))
                assert cache.load_unit(mine) is not None
                same(unit, json.loads(gzip.decompress(ref.read_bytes())), str(f))


def detected(load, path: Path, raw: bytes) -> bool:
    """Whether ``load`` refuses ``raw`` written at ``path`` with a CacheWarning."""
    path.write_bytes(raw)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        out = load(path)
    warned = any(issubclass(w.category, cache.CacheWarning) and str(path) in str(w.message)
                 for w in seen)
    assert (out is None) == warned
    return out is None


def test_truncated_or_flipped_cache_files_are_refused(shared, tmp_path):
    """Any cut or flipped bit of a job file is refused (its header's size and SHA-256), and of a
    unit file too (gzip's CRC-32 and length), but for the gzip header's time and OS bytes, which
    carry no content. The sweeps that then rerun the job or the unit are in test_benchmark.py
    (test_cache_damaged_entry_runs_again, test_cache_damaged_unit_file_runs_the_unit_again)."""
    job = next((shared / "cache").rglob("method-droid-*.pt"))
    unit = next((shared / "cache").rglob("unit-*.json.gz"))
    for src, load in ((job, cache.load_job), (unit, cache.load_unit)):
        whole = src.read_bytes()
        victim = tmp_path / src.name
        for cut in (0, 1, 30, len(whole) // 2, len(whole) - 1):
            assert detected(load, victim, whole[:cut]), (src.name, cut)
        step = max(1, len(whole) // 200)  # some 200 positions over the file
        for pos in range(0, len(whole), step):
            raw = bytearray(whole)
            raw[pos] ^= 1 << (pos % 8)
            if load is cache.load_unit and 4 <= pos <= 9:  # mtime, extra flags, OS
                continue
            assert detected(load, victim, bytes(raw)), (src.name, pos)
        assert not detected(load, victim, whole)
