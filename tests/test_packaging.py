"""The README's install path: `make run`/`make test` take torch from PyTorch's CPU index first.

The Makefile runs here with a fake `pip` that records its arguments (and fails for one index
URL, as an unreachable index does), and a stand-in `python` so that no virtual environment is
made: nothing is installed.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
import warnings
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CPU_INDEX = "https://download.pytorch.org/whl/cpu"
FAKE_PIP = """#!{python}
import json, os, sys
with open(os.environ["FAKE_PIP_LOG"], "a") as log:
    log.write(json.dumps(sys.argv[1:]) + "\\n")
sys.exit(1 if os.environ.get("FAKE_PIP_FAIL") in sys.argv[1:] else 0)
"""

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs make")


def _torch_pin() -> str:
    pin = re.search(r'"(torch==[^"]+)"', (REPO / "pyproject.toml").read_text())
    assert pin, "pyproject.toml has no exact torch pin"
    return pin.group(1)


def _make(tmp_path: Path, target: str, *variables: str, fail: str | None = None):
    """Run ``make target`` with a fake pip; (its calls, the completed process)."""
    venv_bin = tmp_path / "venv" / "bin"
    venv_bin.mkdir(parents=True, exist_ok=True)
    # Exists, so make's `$(BIN)/python` target (python -m venv) is up to date and skipped.
    (venv_bin / "python").write_text("")
    pip = tmp_path / "pip"
    pip.write_text(FAKE_PIP.format(python=sys.executable))
    pip.chmod(0o755)
    log = tmp_path / "pip-calls.jsonl"
    log.unlink(missing_ok=True)
    env = {k: v for k, v in os.environ.items() if k not in ("TORCH_INDEX", "MAKEFLAGS")}
    env.update(FAKE_PIP_LOG=str(log), FAKE_PIP_FAIL=fail or "")
    proc = subprocess.run(
        ["make", "-s", "-C", str(REPO), target, f"VENV={tmp_path / 'venv'}", f"PIP={pip}",
         *variables],
        env=env, capture_output=True, text=True, timeout=60,
    )
    calls = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
    return calls, proc


def _cpu_call(calls: list[list[str]], index: str = CPU_INDEX) -> list[str]:
    first = calls[0]
    assert first[0] == "install" and first[-1] == _torch_pin(), first
    assert first[first.index("--index-url") + 1] == index
    # Quick to fail where the index cannot be reached: no retries, a bounded timeout.
    assert first[first.index("--retries") + 1] == "0"
    assert 0 < float(first[first.index("--timeout") + 1]) <= 30
    return first


@pytest.mark.parametrize(("target", "package"), [("install", "."), ("install-test", ".[test]")])
def test_install_takes_torch_from_the_cpu_index_first(tmp_path, target, package):
    calls, proc = _make(tmp_path, target)
    assert proc.returncode == 0, proc.stderr
    _cpu_call(calls)
    assert calls[1:] == [["install", "-e", package]]
    assert proc.stderr == ""


def test_unreachable_cpu_index_falls_back_to_the_default_index(tmp_path):
    calls, proc = _make(tmp_path, "install", fail=CPU_INDEX)
    assert proc.returncode == 0, proc.stderr
    _cpu_call(calls)
    assert calls[1:] == [["install", _torch_pin()], ["install", "-e", "."]]
    assert "from the default index" in proc.stderr and "TORCH_INDEX" in proc.stderr


def test_torch_index_can_name_another_index_or_none(tmp_path):
    cuda = "https://download.pytorch.org/whl/cu128"
    calls, proc = _make(tmp_path, "install", f"TORCH_INDEX={cuda}")
    assert proc.returncode == 0, proc.stderr
    _cpu_call(calls, index=cuda)
    assert calls[1:] == [["install", "-e", "."]]

    calls, proc = _make(tmp_path, "install", "TORCH_INDEX=")
    assert proc.returncode == 0, proc.stderr
    assert calls == [["install", "-e", "."]]


def test_run_and_test_install_through_the_torch_step():
    # `make -n` prints the recipes without running them.
    for target in ("run", "test"):
        out = subprocess.run(["make", "-n", "-C", str(REPO), target, "VENV=/nonexistent/venv"],
                             capture_output=True, text=True, timeout=60).stdout
        assert f'--index-url "{CPU_INDEX}" "{_torch_pin()}"' in out, target
        assert out.index("--index-url") < out.index("install -e"), target


def test_project_license_is_an_spdx_string():
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert pyproject["project"]["license"] == "Apache-2.0"
    floor = [r for r in pyproject["build-system"]["requires"] if r.startswith("setuptools")]
    assert floor == ["setuptools>=77"]  # the first release that reads an SPDX license string


def test_setuptools_reads_pyproject_without_a_license_warning():
    pytest.importorskip("setuptools", minversion="77")
    from setuptools.config.pyprojecttoml import apply_configuration
    from setuptools.dist import Distribution

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dist = apply_configuration(Distribution(), REPO / "pyproject.toml")
    assert [str(w.message) for w in caught if "license" in str(w.message).lower()] == []
    assert dist.metadata.license_expression == "Apache-2.0"


FAKE_TOOL = """#!/bin/sh
echo "$(basename "$0") $*" >> "{log}"
exit {rc}
"""


@pytest.mark.parametrize("ruff_rc", [1, 0])
def test_make_test_lints_first_and_a_violation_stops_the_build(tmp_path, ruff_rc):
    """`make test` (what `.ci/run` runs) runs `ruff check .` before pytest; ruff's failure
    fails the build and the tests do not run. (Fake ruff, python and pip; Chromium's step
    skipped with ``-o browser-deps``.)"""
    venv_bin = tmp_path / "venv" / "bin"
    venv_bin.mkdir(parents=True)
    log = tmp_path / "calls.txt"
    for tool, rc in (("ruff", ruff_rc), ("python", 0), ("pip", 0)):
        (venv_bin / tool).write_text(FAKE_TOOL.format(log=log, rc=rc))
        (venv_bin / tool).chmod(0o755)
    env = {k: v for k, v in os.environ.items() if k not in ("TORCH_INDEX", "MAKEFLAGS")}
    proc = subprocess.run(["make", "-s", "-C", str(REPO), "test", f"VENV={tmp_path / 'venv'}",
                           "TORCH_INDEX=", "-o", "browser-deps"],
                          env=env, capture_output=True, text=True, timeout=60)
    calls = log.read_text().splitlines()
    assert calls[0] == "pip install -e .[test]"
    assert calls[1] == "ruff check ."
    if ruff_rc:
        assert proc.returncode != 0 and calls[2:] == []
    else:
        assert proc.returncode == 0, proc.stderr
        assert calls[2:] == ["python -m pytest"]


def test_the_ruff_rules_of_pyproject_find_each_kind_of_violation(tmp_path):
    """The lint `make test` runs, with the project's configuration, on a planted file: an
    unused import (pyflakes), unsorted imports (isort), a mutable default (bugbear), an old
    spelling of a type (pyupgrade)."""
    planted = tmp_path / "planted.py"
    planted.write_text("import sys\nimport os\nfrom typing import List\n\n\n"
                       "def f(x: List[int] = []) -> None:\n    print(os.sep, x)\n")
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "--config",
                           str(REPO / "pyproject.toml"), "--output-format", "concise",
                           "--no-cache", str(planted)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    codes = set(re.findall(r"\d+:\d+: ([A-Z]+\d+)", proc.stdout))
    assert {"F401", "I001", "B006", "UP006"} <= codes, proc.stdout
