"""The service extra is complete: a fresh venv with only ``.[service]`` serves a control request.

What the service image installs, checked without an image: a missing dependency of the service (imported by it but
not listed in the extra) fails here, in CI, instead of in a user's container. The service is started with the
Dockerfile's own command and health check (deploy/smoke_check.py, the check that scripts/build-image runs inside
the built image), on a small ONNX policy from tests/fixtures/onnx_models.py.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.fixtures.dockerfile import exec_form, read_stages
from tests.fixtures.onnx_models import write_policy_onnx

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("pyproject.toml", "README.md", "service", "training", "emulator")


@pytest.fixture(scope="module")
def service_venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A venv (no system site-packages) with this checkout installed as ``.[service]``; returns its bin dir."""
    base = tmp_path_factory.mktemp("service-venv")
    source = base / "src"  # a copy, so that the build writes nothing into the working tree
    source.mkdir()
    for name in SOURCES:
        if (ROOT / name).is_dir():
            shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        elif (ROOT / name).exists():
            shutil.copy2(ROOT / name, source / name)
    venv = base / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = subprocess.run([str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet", f"{source}[service]"],
                         capture_output=True, text=True, check=False, timeout=600)
    assert pip.returncode == 0, pip.stdout[-2000:] + pip.stderr[-2000:]
    return venv / "bin"


@pytest.mark.slow
def test_service_extra_has_no_torch_training_or_emulator_dependencies(service_venv: Path) -> None:
    listing = subprocess.run([str(service_venv / "python"), "-m", "pip", "list", "--format", "json"],
                             capture_output=True, text=True, check=True)
    installed = {item["name"].lower() for item in json.loads(listing.stdout)}
    assert {"fastapi", "uvicorn", "onnxruntime", "pydantic-settings", "dpc-buildings"} <= installed
    assert not installed & {"torch", "onnx", "scipy", "pvlib", "pandas", "matplotlib", "cvxpy"}


@pytest.mark.slow
def test_fresh_service_venv_serves_a_control_request(service_venv: Path, tmp_path: Path) -> None:
    _, stages = read_stages(ROOT / "Dockerfile")
    service = stages[-1]
    command = exec_form(service.find("CMD")[0])
    healthcheck = ["CMD", *exec_form(service.find("HEALTHCHECK")[0])]
    models = tmp_path / "models"
    write_policy_onnx(models / "building-3.onnx", ny=3, nu=4, nd=2, gain=5.0, seed=3)
    env = {key: value for key, value in os.environ.items() if not key.startswith(("PYTHON", "DPC_", "VIRTUAL_ENV"))}
    env.update(PATH=f"{service_venv}{os.pathsep}{env['PATH']}", DPC_MODEL_DIR=str(models), DPC_WORKERS="1")
    result = subprocess.run(
        [str(service_venv / "python"), str(ROOT / "deploy" / "smoke_check.py"), "--command", json.dumps(command),
         "--healthcheck", json.dumps(healthcheck), "--timeout", "60", "--allow-root"],
        cwd=tmp_path, env=env, capture_output=True, text=True, check=False, timeout=180)
    assert result.returncode == 0, result.stdout + result.stderr[-3000:]
    lines = result.stdout.splitlines()
    (post,) = [line for line in lines if "POST /v1/control" in line]
    assert post.startswith("smoke check ok: POST /v1/control on model 'building-3': 200, 32x4 controls inside the "
                           "bounds, ")
    assert int(post.rsplit(", ", 1)[1].split()[0]) > 0  # the gain-5 policy needs clipping: the bounds were applied
    assert "smoke check ok: HEALTHCHECK: exit 0" in lines
    assert "smoke check ok: import torch: ModuleNotFoundError" in lines
