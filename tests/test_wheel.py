"""``droid-rl train`` from a wheel, outside the checkout: the recipe it runs is library code.

The wheel is built from a copy of the package's sources (so the checkout gets no ``build/``), with
this environment's setuptools (``--no-build-isolation``: nothing is downloaded), installed with
``pip install --target`` into a folder of its own, and its console script runs from a folder that
is not the checkout, with that folder alone on ``PYTHONPATH`` (the dependencies, torch and the
rest, come from this interpreter's environment).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _run(argv, **kwargs) -> subprocess.CompletedProcess:
    done = subprocess.run(argv, capture_output=True, text=True, check=False, **kwargs)
    assert done.returncode == 0, f"{argv[:4]}...: {done.stdout[-2000:]}\n{done.stderr[-3000:]}"
    return done


@pytest.mark.slow
def test_train_from_a_wheel(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, src / name)
    for package in ("droid_rl", "envs"):
        shutil.copytree(ROOT / package, src / package,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    wheels = tmp_path / "wheels"
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
          "-w", str(wheels), str(src)], timeout=300)
    (wheel,) = wheels.glob("droid_rl-*.whl")
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
    assert "droid_rl/recipes/cartpole.py" in names
    assert not any(n.startswith("recipes/") for n in names)  # the scripts are not installed

    site = tmp_path / "site"
    _run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site),
          str(wheel)], timeout=300)
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "OMP_NUM_THREADS": "1"}
    where = _run([sys.executable, "-c",
                  "import droid_rl, envs; print(droid_rl.__file__); print(envs.__file__)"],
                 cwd=work, env=env, timeout=120)
    assert all(Path(p).is_relative_to(site) for p in where.stdout.split()), where.stdout

    out = work / "out"
    trained = _run([str(site / "bin" / "droid-rl"), "train", "cartpole", "--out", str(out),
                    "--max-steps", "20", "--iterations", "3", "--methods", "droid",
                    "--no-downstream", "--logger", "none", "--no-progress"],
                   cwd=work, env=env, timeout=300)
    assert "droid" in trained.stdout
    assert (out / "results.json").is_file() and (out / "report.md").is_file()
    # the model file loads back (in the installed package, from outside the checkout)
    script = ("import sys; from droid_rl.methods import load_method; "
              "print(load_method(sys.argv[1]).method.name)")
    loaded = _run([sys.executable, "-c", script, str(out / "droid.pt")], cwd=work, env=env,
                  timeout=120)
    assert loaded.stdout.split()[-1] == "droid"
