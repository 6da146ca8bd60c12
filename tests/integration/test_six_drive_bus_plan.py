"""How many buses a 6- or 7-DOF arm needs at 1 kHz (docs/can.md, the bus budget): `nldamp config check` of a robot
file plans every drive's frames and the ATI sensor's, and refuses a bus above 90 % load, naming it and the fix."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from nldamp.hal.can.busplan import Bus, plan_buses
from tests.integration._zenoh import REPO


def _file(tmp_path: Path, joints: int, buses: int) -> Path:
    """A CAN robot of ``joints`` drives spread over ``buses`` buses two by two, the sensor on the last."""
    # (stop_damping 4: the default 50 would throw these light links, T · λ_max(M⁻¹ D) ≈ 9 — config check refuses it)
    tables = "".join(f"[[robot.joints]]\nname = \"j{j + 1}\"\nmass = 2.0\nlength = 0.2\nnode = {j + 1}\n"
                     f"bus = {min(j // 2, buses - 1)}\nstop_damping = 4.0\n" for j in range(joints))
    channels = ", ".join(f'"can{i}"' for i in range(buses))
    path = tmp_path / f"arm{joints}-{buses}.toml"
    path.write_text(f"[robot]\nid = \"arm{joints}\"\n{tables}[backend]\nkind = \"can\"\n"
                    f"[can]\nchannels = [{channels}]\nsensor_bus = {buses - 1}\n"
                    f"[task]\nq0 = [{', '.join(['0.3'] * joints)}]\n[loop]\nrate = 1000.0\n")
    return path


def _check(path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "nldamp.cli", "config", "check", str(path)], capture_output=True,
                          text=True, cwd=REPO, timeout=120)


@pytest.mark.parametrize("joints", [6, 7])
def test_a_six_or_seven_drive_arm_on_one_bus_at_1_khz_is_refused_naming_the_load(tmp_path: Path,
                                                                                  joints: int) -> None:
    out = _check(_file(tmp_path, joints, 1))
    assert out.returncode == 2, out.stdout
    assert "can0" in out.stderr and "load" in out.stderr, out.stderr


@pytest.mark.parametrize("joints", [6, 7])
def test_four_buses_carry_it_two_drives_a_bus(tmp_path: Path, joints: int) -> None:
    out = _check(_file(tmp_path, joints, 4))
    assert out.returncode == 0, out.stderr
    # three buses are not enough: the last would carry the sensor beside one or two drives
    assert _check(_file(tmp_path, joints, 3)).returncode == 2


def test_the_figures_of_the_bus_budget() -> None:
    # docs/can.md: two drives fill 70.7 % of a 1 Mbit/s bus at 1 kHz, a drive and the sensor 68.6 %
    plan = plan_buses([Bus(f"can{i}") for i in range(4)], {j + 1: f"can{min(j // 2, 3)}" for j in range(7)},
                      1000.0, ati_base=0x68, ati_bus="can3")
    assert [round(plan.bus(f"can{i}").load * 100, 1) for i in range(4)] == [70.7, 70.7, 70.7, 68.6]
