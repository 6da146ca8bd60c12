"""`nldamp tune`: the gains it prints reproduce their metrics in `nldamp simulate`, and the service takes them."""

from __future__ import annotations

import contextlib
import io
import json
import shlex
import tomllib
from pathlib import Path

import numpy as np
import pytest

from nldamp.app import tune
from nldamp.app.config import example, parse
from nldamp.app.report import snippet
from nldamp.cli import main
from nldamp.control.force_loop import ForceLaw
from nldamp.control.metrics import METRIC_NAMES
from nldamp.model.planar import PlanarArm
from nldamp.sim.batch import LawBatch, simulate_batch
from nldamp.sim.scenario import Scenario

SIM_CONFIG = Path(__file__).resolve().parents[2] / "deploy" / "nldamp-sim.toml"


@pytest.fixture(scope="module")
def tuned(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    out = tmp_path_factory.mktemp("tune")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["tune", "--grid", "coarse", "--generations", "0", "--max-overshoot", "10", "--json",
                     "--duration", "0.6", "--out", str(out)])
    assert code == 0
    data: dict[str, object] = json.loads(buf.getvalue())
    data["_out"] = str(out)
    return data


def test_json_has_every_family_and_the_bound(tuned: dict[str, object]) -> None:
    assert {"linear", "nonlinear", "improved", "bound", "sweep", "scenario"} <= set(tuned)
    for fam in ("linear", "nonlinear", "improved"):
        entry = tuned[fam]
        assert isinstance(entry, dict)
        assert list(entry["metrics"]) == list(METRIC_NAMES)
        assert entry["metrics"]["overshoot_pct"] <= 10.0
    bound = tuned["bound"]
    assert isinstance(bound, dict) and bound["metrics"]["overshoot_pct"] == 0.0
    assert (bound["c_min"], bound["c_max"]) == (20.0, 420.0)  # the paper's nonlinear controller's range
    assert Path(str(tuned["_out"]), "pareto.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("family", ["linear", "nonlinear", "improved"])
def test_printed_gains_reproduce_their_metrics_in_simulate(tuned: dict[str, object], family: str,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    entry = tuned[family]
    assert isinstance(entry, dict)
    argv = shlex.split(entry["simulate"])
    assert argv[:2] == ["nldamp", "simulate"]
    capsys.readouterr()
    assert main([*argv[1:], "--json"]) == 0
    got = next(iter(json.loads(capsys.readouterr().out)["controllers"].values()))
    for name, want in entry["metrics"].items():
        if want is None:
            assert got[name] is None, name
        else:
            assert got[name] == pytest.approx(want, rel=1e-9, abs=1e-9), name


@pytest.mark.parametrize("family", ["linear", "nonlinear", "improved"])
def test_the_config_table_is_one_the_service_accepts(tuned: dict[str, object], family: str) -> None:
    entry = tuned[family]
    assert isinstance(entry, dict)
    g = entry["gains"]
    law = ForceLaw.make(g["ka"], g["kv"], g["alpha"], g["sigma"], horizon=g.get("horizon"))
    text = example("sim")
    data = tomllib.loads(text)
    data["controller"] = tomllib.loads(snippet(family, law))["controller"]
    controller = parse(data, "tuned.toml").spec.controller
    assert list(controller.kv or ()) == g["kv"]
    assert family != "improved" or list(controller.horizon or ()) == g["horizon"]


def test_auto_tune_meets_the_spec_and_is_what_simulate_gives() -> None:
    sc = Scenario(gap=0.02, force=30.0, k_f=20_000.0, duration=0.5)
    grid = tune.Grid.coarse()
    sweeps = tune.sweep(sc, grid, families=["nonlinear"])
    law, metrics = tune.autotune(sc, "nonlinear", 15.0, sweeps["nonlinear"], generations=1)
    assert metrics is not None and metrics.overshoot_pct <= 15.0 and metrics.settling_time_s is not None
    start = sweeps["nonlinear"].best(15.0)
    assert start is not None
    assert metrics.settling_time_s <= sweeps["nonlinear"].settling[start] + 1e-12  # seeded with the grid's best
    again = simulate_batch(sc, LawBatch.of([law])).metrics[0]  # what the search saw of it
    assert again is not None and again.settling_time_s == pytest.approx(metrics.settling_time_s, abs=1e-12)
    assert again.overshoot_pct == pytest.approx(metrics.overshoot_pct, rel=1e-9, abs=1e-9)


def test_the_bang_bang_bound_beats_every_overshoot_free_controller_in_its_range() -> None:
    sc = Scenario(duration=0.6)
    c_min, c_max = 20.0, 420.0  # the paper's nonlinear controller's range
    bound = tune.bang_bang(sc, c_min, c_max, switches=60)
    assert bound.metrics is not None and bound.metrics.overshoot_pct == 0.0
    assert bound.metrics.settling_time_s is not None
    laws = [ForceLaw.make(1.0, kv, c_max - kv, s, horizon=h) for kv in (20.0, 40.0, 80.0) for s in (0.1, 0.3, 1.0)
            for h in (None, 0.003, 0.01)]
    res = simulate_batch(sc, LawBatch.of(laws))
    free = np.isfinite(res.settling_time_s) & (res.overshoot_pct <= 0.0)
    assert free.sum() >= 3  # some of them are overshoot-free, and none is faster
    assert bound.metrics.settling_time_s < res.settling_time_s[free].min()


def test_tune_refuses_bad_input(capsys: pytest.CaptureFixture[str]) -> None:
    for argv, message in ((["--max-overshoot", "-1"], "max overshoot [%] must be >= 0"),
                          (["--grid", "huge"], "invalid choice"),
                          (["--bound-range", "420,20"], "a damping range is LO,HI"),
                          (["--workers", "-2"], "workers must be a whole number ≥ 0"),
                          (["--generations", "two"], "generations must be a whole number ≥ 0"),
                          (["--config", str(SIM_CONFIG), "--force", "30"], "drop --force"),
                          (["--config", "/nonexistent.toml"], "cannot read the config")):
        try:
            code = main(["tune", *argv])
        except SystemExit as exc:
            code = int(exc.code or 0)
        assert code == 2
        assert message in capsys.readouterr().err


def test_stability_reports_margins_for_any_gains(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["stability", "--json"]) == 0  # the paper's nonlinear controller
    report = json.loads(capsys.readouterr().out)
    assert report["stable"] and not report["xtx_proof_applies"]
    x = report["axes"][0]
    assert (x["c_min"], x["c_max"]) == (20.0, 420.0)
    assert x["outer_decay_per_s"] == pytest.approx(10.0)  # roots of s² + 20 s + 10⁴: −10 ± 99.5j
    assert main(["stability", "--controller", "low_damping", "--kv", "0"]) == 1  # no damping at all
    assert "not Hurwitz at c = 0" in capsys.readouterr().out


def test_tuned_gains_come_with_their_margins(tuned: dict[str, object]) -> None:
    for fam in ("linear", "nonlinear", "improved"):
        entry = tuned[fam]
        assert isinstance(entry, dict)
        assert entry["stability"]["stable"] and entry["stability"]["outer_decay_per_s"] > 0


def test_the_spec_comes_from_a_service_config(tmp_path: Path) -> None:
    from nldamp.cli import build_parser
    from nldamp.cli.tune import tune_spec

    text = SIM_CONFIG.read_text().replace("force = 20.0", "force = 30.0").replace("stiffness = 10000.0",
                                                                                 "stiffness = 20000.0")
    path = tmp_path / "robot.toml"
    path.write_text(text)
    spec, config = tune_spec(build_parser().parse_args(["tune", "--config", str(path)]))
    sc = spec.scenario()
    assert (sc.force, sc.k_f, sc.gap) == (30.0, 20000.0, 0.05) and config is not None


def test_a_tune_from_a_service_config_keeps_its_arm_rate_and_limits(tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    text = SIM_CONFIG.read_text().replace("tau_max = 9830.1 ", "tau_max = 2500.0 ")
    for heavy, light in (("10.0", "9.0"), ("8.0", "7.0"), ("6.0", "5.0")):
        text = text.replace(f"mass = {heavy} ", f"mass = {light} ")
    path = tmp_path / "robot.toml"
    path.write_text(text)
    assert main(["tune", "--config", str(path), "--grid", "coarse", "--generations", "0", "--duration", "0.5",
                 "--max-overshoot", "25", "--json", "--law", "linear"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["scenario"]["rate_hz"] == 1000.0 and data["scenario"]["arm"]["masses_kg"] == [9.0, 7.0, 5.0]
    assert data["limits"]["tau_max"] == [2500.0] * 3
    found = [f for f in ("linear", "nonlinear", "improved") if data[f] is not None]
    assert "linear" in found
    for fam in found:
        entry = data[fam]
        argv = shlex.split(entry["simulate"])
        assert "--config" in argv and "--force" not in argv  # the file says the arm and the task
        assert main([*argv[1:], "--json"]) == 0
        got = next(iter(json.loads(capsys.readouterr().out)["controllers"].values()))
        assert got["settling_time_s"] == pytest.approx(entry["metrics"]["settling_time_s"], abs=1e-12)
        assert got["overshoot_pct"] == pytest.approx(entry["metrics"]["overshoot_pct"], rel=1e-9, abs=1e-9)
        g = entry["gains"]
        law = ForceLaw.make(g["ka"], g["kv"], g["alpha"], g["sigma"], horizon=g.get("horizon"))
        sc = Scenario(arm=PlanarArm((9.0, 7.0, 5.0), (1.0, 0.8, 0.6)), duration=0.5)
        peaks = simulate_batch(sc, LawBatch.of([law]), 1000.0)
        assert np.all(peaks.max_torque <= 2500.0)  # within the file's limits


def test_tune_says_when_nothing_meets_the_spec(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["tune", "--grid", "coarse", "--generations", "0", "--duration", "0.08", "--json"]) == 3
    data = json.loads(capsys.readouterr().out)
    assert data["improved"] is None  # 0.08 s: too short for any of them to settle
