"""Every demo runs, at reduced size."""

import os
import pathlib
import subprocess
import sys

import pytest

DEMOS = sorted((pathlib.Path(__file__).parents[1] / "demos").glob("demo_*.py"))


@pytest.mark.serial
@pytest.mark.parametrize("demo", DEMOS, ids=[d.stem for d in DEMOS])
def test_demo_runs(demo, tmp_path):
    env = os.environ | {"UFL_SMOOTH_DEMO_N": "11", "UFL_SMOOTH_OUT": str(tmp_path)}
    subprocess.run([sys.executable, str(demo)], check=True, env=env, cwd=tmp_path,
                   capture_output=True, timeout=600)
    assert any(tmp_path.glob("*.png")) and any(tmp_path.glob("*.msh"))
