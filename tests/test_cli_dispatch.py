"""The package command lines: every command has --help, and bad input ends in one line and exit code 2."""

from __future__ import annotations

from pathlib import Path

import pytest

from emulator.__main__ import COMMANDS as EMULATOR_COMMANDS
from emulator.__main__ import main as emulator_main
from training.__main__ import COMMANDS as TRAINING_COMMANDS
from training.__main__ import main as training_main

CASES = [(emulator_main, c) for c in EMULATOR_COMMANDS] + [(training_main, c) for c in TRAINING_COMMANDS]
IDS = [f"emulator-{c}" for c in EMULATOR_COMMANDS] + [f"training-{c}" for c in TRAINING_COMMANDS]


@pytest.mark.parametrize(("main", "command"), CASES, ids=IDS)
def test_every_command_has_help(main, command: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main([command, "--help"])
    assert exit_info.value.code == 0
    assert f"{command}" in capsys.readouterr().out


def test_a_refused_argument_is_one_line_and_exit_code_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = emulator_main(["loadtest", "--url", "http://10.1.2.3:8000", "--buildings", "1", "--duration", "1",
                          "--out", str(tmp_path / "load")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("python -m emulator loadtest: error: url host '10.1.2.3' is not a loopback address")
    assert "Traceback" not in err
    assert not (tmp_path / "load").exists()


def test_a_missing_dataset_is_one_line_and_exit_code_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = training_main(["sysid", "--data", str(tmp_path / "missing.csv"), "--out", str(tmp_path / "ssm")])
    err = capsys.readouterr().err
    assert code == 2
    assert "missing.csv" in err
    assert "Traceback" not in err
