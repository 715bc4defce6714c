"""What a new user sees from the model commands when something is missing: one line, no traceback."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest


def run_command(code: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**os.environ, **env})


def test_without_the_training_extras_each_command_says_what_to_install():
    for command in ("train", "export", "info"):
        result = run_command(f"import sys; sys.modules['torch'] = None\nfrom model import cli; cli.{command}()")
        assert result.returncode != 0 and "Traceback" not in result.stderr, result.stderr
        assert "training extras" in result.stderr and "torch==2.13.0" in result.stderr
        assert "download.pytorch.org/whl/cpu" in result.stderr  # the CPU build, also on a stock machine


@pytest.mark.slow
def test_without_data_train_and_eval_name_the_folder_and_leave_nothing(tmp_path):
    out = tmp_path / "run"
    for argv in (["--horizon", "10", "--epochs", "1", "--out", str(out)],
                 ["--dataset", "h36m", "--horizon", "10", "--folder", "S11"]):
        command = "train" if "--out" in argv else "evaluate"
        result = run_command(f"import sys; sys.argv = ['mgcn'] + {argv!r}\nfrom model import cli; cli.{command}()",
                             MGCN_DATA_ROOT=str(tmp_path / "nothing"))
        assert result.returncode != 0 and "Traceback" not in result.stderr, result.stderr
        assert str(tmp_path / "nothing" / "h36m") in result.stderr and "MGCN_DATA_ROOT" in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
    assert not out.exists()
