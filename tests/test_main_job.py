"""The main job end to end (``make demo``) on a small building of its own: data, SSM, policy, the service started
and stopped, the three loops, the comparison; then a second ``make demo`` that re-runs nothing."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from emulator.plant.envelope import save_envelope
from tests.fixtures.toy_plant import toy_disturbances, toy_envelope

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


@pytest.mark.skipif(shutil.which("make") is None, reason="needs make")
def test_make_demo_runs_the_pipeline_on_an_own_building_and_then_skips_every_stage(tmp_path: Path) -> None:
    save_envelope(toy_envelope(("hall", "study", "loft")), tmp_path / "house.npz")
    weather = toy_disturbances(11 * 96, start="2026-03-01")
    pd.DataFrame({"time": [t.isoformat() for t in weather.times],
                  "ambient_temperature": weather.values[:, 0]}).to_csv(tmp_path / "weather.csv", index=False)
    (tmp_path / "scripts").symlink_to(ROOT / "scripts")
    (tmp_path / "pyproject.toml").symlink_to(ROOT / "pyproject.toml")  # the install stamp's prerequisite
    (tmp_path / "stamp").touch()
    make = ["make", "--no-print-directory", "-f", str(ROOT / "Makefile"), "demo", f"PY={sys.executable}",
            f"STAMP={tmp_path / 'stamp'}",
            "ENVELOPE=house.npz", "DISTURBANCES=weather.csv", "SYSID_DAYS=6",
            "SYSID_ARGS=--epochs 3 --window 32 --horizon 32 --no-progress",
            "POLICY_ARGS=--updates 30 --ensemble 1 --no-progress", "LOOP_DAYS=0.5", "LOOP_START=2026-03-09"]
    # run as a make of its own, also under `make test` (no "Entering directory" lines, no inherited flags)
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MAKELEVEL", "MFLAGS")}
    first = subprocess.run(make, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert first.returncode == 0, first.stderr[-3000:]
    assert "scripts/with_service.py --model-dir artifacts" in first.stdout  # the DPC loop went over HTTP
    table = (tmp_path / "reports" / "comparison.txt").read_text().splitlines()
    assert [row.split()[1] for row in table[2:5]] == ["dpc", "rbc", "mpc"]
    for controller in ("dpc", "rbc", "mpc"):
        kpis = json.loads((tmp_path / "reports" / controller / "kpis.json").read_text())
        assert kpis["complete"] is True and kpis["steps"] == 48 and kpis["input_violations"] == 0
        assert kpis["fallback_steps"] == 0 and kpis["zones"] == ["hall", "study", "loft"]
        assert kpis["start"] == "2026-03-09T00:00:00+00:00" and kpis["energy_kwh"] > 0
        frame = pd.read_csv(tmp_path / "reports" / controller / "trajectory.csv", nrows=1)
        assert frame["time"].iloc[0] == "2026-03-09T00:00:00+00:00"  # the CSV's rows at LOOP_START, not its first
    dpc = json.loads((tmp_path / "reports" / "dpc" / "kpis.json").read_text())
    assert dpc["model"]["name"] == "policy"
    # the plain client: every step answered by the served policy, no client-side feedback recorded
    assert dpc["fallback_reasons"] == {} and list(dpc["answered_by"].values()) == [48]
    assert list(dpc["answered_by"])[0].startswith(f"policy {dpc['model']['version']} ")
    assert not {"coast_limit", "final_band_shift_k", "offset_feedback_gain_per_h"} & set(dpc)
    data = pd.read_csv(tmp_path / "data" / "sysid.csv", usecols=["time"])
    assert data["time"].iloc[0] == "2026-03-01T00:00:00+00:00" and len(data) == 6 * 96
    assert (tmp_path / "artifacts" / "policy.onnx").stat().st_size > 10_000
    again = subprocess.run(make, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and " -m " not in again.stdout  # nothing re-run, the table printed again
    assert again.stdout.strip().splitlines()[2:5] == table[2:5]
    # a changed variable re-runs exactly the stages it affects (make -n: what would run)
    def would_run(**changed: str) -> str:
        argv = [a for a in make if a.split("=")[0] not in changed] + [f"{k}={v}" for k, v in changed.items()]
        dry = subprocess.run([*argv, "-n"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
        assert dry.returncode == 0, dry.stderr[-2000:]
        return dry.stdout

    stages = {"generate": " -m emulator generate", "sysid": " -m training sysid", "policy": " -m training policy",
              "dpc": "--controller dpc", "rbc": "--controller rbc", "mpc": "--controller mpc",
              "compare": " -m emulator compare"}

    def stages_of(output: str) -> list[str]:
        return [name for name, marker in stages.items() if marker in output]

    assert stages_of(would_run(LOOP_DAYS="0.25")) == ["dpc", "rbc", "mpc", "compare"]
    assert stages_of(would_run(POLICY_ARGS="--updates 31 --ensemble 1 --no-progress")) == ["policy", "dpc", "compare"]
    assert stages_of(would_run(SEED="1")) == list(stages)
    (tmp_path / "stamp").touch()  # a re-install
    assert stages_of(would_run()) == []
    # a goal that runs no stage writes no settings: after it, the demo's stages are still up to date
    lint = subprocess.run([*[a for a in make if a != "demo"], "lint", f"BIN={Path(sys.executable).parent}",
                           "SEED=9"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert lint.returncode in (0, 2)  # ruff finds nothing to lint here, or fails: either way no stage ran
    assert stages_of(would_run()) == []
