"""`nldamp simulate`: outputs, JSON, and clear errors for bad input that create nothing."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nldamp.cli import main
from nldamp.control.metrics import METRIC_NAMES


def test_json_has_the_documented_shape(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--json", "--rate", "1000"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert set(data) == {"scenario", "controllers"}
    assert set(data["controllers"]) == {"high_damping", "low_damping", "nonlinear_damping", "improved"}
    for metrics in data["controllers"].values():
        assert list(metrics) == list(METRIC_NAMES)
    sc = data["scenario"]
    assert sc["q0_rad"] == [0.3, 0.9, 0.6]
    assert sc["normal_angle_rad"] == pytest.approx(1.7)
    assert sc["rate_hz"] == 1000.0


def test_writes_csv_pngs_and_metrics(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "o"
    assert main(["simulate", "--rate", "1000", "--duration", "0.3", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "nonlinear_damping" in printed and "settling_time_s" in printed
    for name in ("high_damping", "low_damping", "nonlinear_damping"):
        header = (out / f"{name}.csv").read_text().splitlines()[0].split(",")
        data = np.loadtxt(out / f"{name}.csv", delimiter=",", skiprows=1)
        assert data.shape == (3001, len(header))
        assert header[0] == "t_s" and "f_normal_n" in header and "rho_x" in header
    for png in ("fx", "fy", "tau_z", "f_normal", "arm"):
        assert (out / f"{png}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "metrics.json").read_text())["controllers"]


def test_gain_overrides_change_the_result(capsys: pytest.CaptureFixture[str]) -> None:
    main(["simulate", "--json", "--rate", "1000", "--controller", "low_damping"])
    base = json.loads(capsys.readouterr().out)["controllers"]["low_damping"]
    main(["simulate", "--json", "--rate", "1000", "--controller", "low_damping", "--kv", "150"])
    high = json.loads(capsys.readouterr().out)["controllers"]["low_damping"]
    main(["simulate", "--json", "--rate", "1000", "--controller", "high_damping"])
    preset = json.loads(capsys.readouterr().out)["controllers"]["high_damping"]
    assert high == preset != base


@pytest.mark.parametrize(("args", "message"), [
    (["--rate", "3000"], "must divide the plant rate"),
    (["--rate", "0"], "rate [Hz] must be > 0"),
    (["--sigma", "0"], "sigma must be > 0"),
    (["--kv", "-1"], "kv must be >= 0"),
    (["--ka", "1,2"], "ka takes one value, three"),
    (["--ka", "1,1,1,1,1,1"], "controller ka: one value or 3 (x, y, φ) for this arm's task, got 6"),
    (["--alpha", "nan"], "alpha must be finite"),
    (["--duration", "abc"], "duration [s] must be a number"),
    (["--tilt", "2"], "tilt must be within"),
    (["--duration", "0.00001"], "at least one control period"),
    (["--gap", "1.9"], "beyond the arm's reach"),
    (["--gap", "3"], "--gap (task.gap): expected > 0 and ≤ 2, got 3.0"),  # the bound of the file's key
    (["--controller", "pid"], "invalid choice"),
    (["--controller", "nonlinear_damping", "--horizon", "0.003"], "--horizon is a gain of the improved law"),
    (["--controller", "improved", "--horizon", "-1"], "horizon [s] must be >= 0"),
    (["--stiffness", "0"], "stiffness [N/m] must be > 0"),
])
def test_bad_input_fails_clearly_and_creates_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                     args: list[str], message: str) -> None:
    out = tmp_path / "never"
    assert _exit_code(["simulate", "--out", str(out), *args]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def _exit_code(argv: list[str]) -> int:
    """main()'s exit status, whether argparse rejected the input (SystemExit) or main() returned it."""
    try:
        return main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


def test_an_output_path_that_is_a_file_is_refused_clearly(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    taken = tmp_path / "taken"
    taken.write_text("keep me")
    assert main(["simulate", "--rate", "1000", "--duration", "0.01", "--out", str(taken), "--no-plots"]) == 2
    assert "cannot write the results to" in capsys.readouterr().err
    assert taken.read_text() == "keep me"


def test_json_names_the_gains_it_ran_with(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "--json", "--rate", "500", "--controller", "low_damping", "--ka", "2"]) == 0
    sc = json.loads(capsys.readouterr().out)["scenario"]
    assert sc["gains"]["low_damping"]["ka"] == [2.0, 2.0, 2.0]
    # the scenario's inner gains are the paper's, capped at 500 Hz (ω_p·T ≤ 0.5), whatever --ka
    assert sc["inner_gains"] == {"kp": [62500.0] * 3, "kd": [500.0] * 3, "capped": True}


def test_console_script_runs(tmp_path: Path) -> None:
    env = {**os.environ, "MPLBACKEND": "Agg"}
    script = Path(sys.executable).with_name("nldamp")  # the entry point pip installed beside python
    assert script.exists(), f"{script} missing: pip install -e . installs it"
    proc = subprocess.run([str(script), "simulate", "--json", "--rate", "500",
                           "--controller", "nonlinear_damping", "--duration", "0.5"],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads(proc.stdout)["controllers"]["nonlinear_damping"]
    assert metrics["contact_time_s"] == pytest.approx(0.094, abs=0.005)
    assert not (tmp_path / "nldamp-out").exists()  # --json alone writes no files


def test_the_improved_law_with_its_own_flags(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["simulate", "--json", "--rate", "1000", "--duration", "0.4", "--controller", "improved"]
    assert main(argv) == 0
    base = json.loads(capsys.readouterr().out)
    assert base["scenario"]["gains"]["improved"]["horizon"] == [0.01] * 3
    assert main([*argv, "--horizon", "0.001,0.002,0.003", "--stiffness", "20000"]) == 0
    other = json.loads(capsys.readouterr().out)
    assert other["scenario"]["gains"]["improved"]["horizon"] == [0.001, 0.002, 0.003]
    assert other["scenario"]["k_f_n_per_m"] == 20000.0
    assert other["controllers"]["improved"] != base["controllers"]["improved"]
