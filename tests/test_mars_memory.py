"""The memory benchmark's per-job high-water mark: it rises with what a job holds and resets."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(
    not Path("/proc/self/clear_refs").exists(), reason="reads the Linux kernel's VmHWM"
)


_PEAK_PROBE = """
import importlib.util, sys
import numpy as np
spec = importlib.util.spec_from_file_location("mars_memory", sys.argv[1])
bench = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench)
bench.reset_peak()
before = bench.peak_bytes()
block = np.ones(200_000_000 // 8)  # 200 MB, every page touched
held = bench.peak_bytes()
del block
bench.reset_peak()
print(before, held, bench.peak_bytes())
"""


def test_peak_counts_a_held_allocation_and_resets_after_it_is_freed():
    """Measured in a fresh process, as the benchmark runs: an xdist worker that had run many tests
    before was seen to keep the freed 200 MB resident (its C heap's state, not the mark's), and the
    mark is what this test checks."""
    done = subprocess.run([sys.executable, "-c", _PEAK_PROBE, str(ROOT / "benchmarks" / "mars_memory.py")],
                          capture_output=True, text=True, cwd=ROOT, check=False, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    before, held, after = map(int, done.stdout.split())
    assert held - before >= 180e6
    assert held - after >= 150e6


def test_each_job_frees_its_own_cycles_and_leaves_nothing_frozen():
    """What run_job does around each job (released_after): a buffer left in a cycle inside the job
    (as a finished CQL run leaves its replay buffer) is freed as the job ends, although
    only the job's own objects are scanned; what was frozen meanwhile is thawed, so a cycle that
    was garbage before the job is still collected afterwards; a freeze the process made itself is
    kept."""
    import gc
    import weakref

    import torch

    from droid_rl.protocol.job_process import released_after

    class Holder:
        pass

    def cycle() -> weakref.ref:
        holder = Holder()
        holder.me, holder.tensor = holder, torch.ones(1000)
        return weakref.ref(holder.tensor)

    if gc.get_freeze_count():
        pytest.skip("this process already froze objects")
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        before = cycle()
        with released_after():
            inside = cycle()
            assert inside() is not None
        assert inside() is None
        assert gc.get_freeze_count() == 0
        gc.collect()
        assert before() is None

        # objects the process froze itself stay frozen, and the job's cycles are still freed
        gc.freeze()
        assert gc.get_freeze_count() > 0
        with released_after():
            inside = cycle()
        assert inside() is None
        assert gc.get_freeze_count() > 0  # (a frozen object freed by its refcount leaves the count)
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()
