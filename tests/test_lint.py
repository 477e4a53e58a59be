"""Style: ruff with the pydocstyle (Google) rules, as configured in pyproject.toml."""

import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).parents[1]


@pytest.mark.serial
def test_ruff_clean():
    ruff = pathlib.Path(sys.executable).parent / "ruff"
    run = subprocess.run([str(ruff), "check", "ufl_smooth", "forms", "tests", "demos",
                          "benchmarks"], cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout
