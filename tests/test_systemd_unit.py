"""``systemd/robot.service``: systemd's own checks, the directives the firmware relies on, and
the stop path it runs (``robot motors-off`` on gpiozero's MockFactory and the pty controller).

``systemd-analyze verify`` exits 0 on warnings, so the test fails on any output. It checks
that every ``Exec*=`` binary exists, so the unit is verified byte for byte inside a scratch
root (``--root``) holding this machine's unit library, the unit at its installed path and an
executable at ``/opt/robot/venv/bin/robot``.
"""

from __future__ import annotations

import argparse
import asyncio
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import serial
from gpiozero import Device
from gpiozero.pins.mock import MockFactory

from drivers import motor_protocol as mp
from drivers.fake_controller import FakeMotorController
from robot import check
from robot.cli import _Parser
from robot.commands import check as check_command
from robot.commands import motors_off
from robot.config import load_config
from robot.errors import ConfigError, UsageError
from tests.contract.support import eventually, run

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "systemd" / "robot.service"
INSTALLED = Path("/etc/systemd/system/robot.service")
ROBOT_BIN = "/opt/robot/venv/bin/robot"
#: the exposure systemd-analyze security may give the unit at most (0 safe .. 10 unsafe)
MAX_EXPOSURE = 4.5


def unit_entries() -> list[tuple[str, str, str]]:
    """(section, key, value) for every assignment, in order (keys repeat: DeviceAllow=...)."""
    entries = []
    section = ""
    for raw in UNIT.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        entries.append((section, key.strip(), value.strip()))
    return entries


def values(key: str, section: str = "Service") -> list[str]:
    return [v for s, k, v in unit_entries() if s == section and k == key]


def value(key: str, section: str = "Service") -> str:
    found = values(key, section)
    assert len(found) == 1, f"{key}= appears {len(found)} times in [{section}]"
    return found[0]


def environment() -> dict[str, str]:
    return dict(item.split("=", 1) for line in values("Environment") for item in shlex.split(line))


@pytest.fixture
def scratch_root(tmp_path: Path) -> Path:
    """A root with this machine's unit library, the unit installed and the robot executable."""
    root = tmp_path / "root"
    shutil.copytree("/usr/lib/systemd/system", root / "usr/lib/systemd/system", symlinks=True)
    (root / "lib").symlink_to("usr/lib")
    (root / "etc/systemd/system").mkdir(parents=True)
    shutil.copyfile(UNIT, root / INSTALLED.relative_to("/"))
    binary = root / ROBOT_BIN.lstrip("/")
    binary.parent.mkdir(parents=True)
    binary.write_text("#!/bin/sh\nexit 0\n")
    binary.chmod(0o755)
    return root


def verify(root: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["systemd-analyze", "verify", "--recursive-errors=no", f"--root={root}", str(INSTALLED)],
        capture_output=True, text=True, timeout=60,
    )


# -- systemd's checks ---------------------------------------------------------------------------


def test_systemd_analyze_verify_prints_nothing(scratch_root: Path) -> None:
    assert (scratch_root / INSTALLED.relative_to("/")).read_bytes() == UNIT.read_bytes()
    result = verify(scratch_root)
    assert result.stdout + result.stderr == ""
    assert result.returncode == 0


def test_verify_in_the_scratch_root_reports_what_is_wrong(scratch_root: Path) -> None:
    installed = scratch_root / INSTALLED.relative_to("/")
    installed.write_text(UNIT.read_text().replace("Type=notify", "Type=notify\nWatchdogSecs=2s"))
    typo = verify(scratch_root)
    assert "Unknown key 'WatchdogSecs' in section [Service]" in typo.stdout + typo.stderr
    shutil.copyfile(UNIT, installed)
    (scratch_root / ROBOT_BIN.lstrip("/")).unlink()
    missing = verify(scratch_root)
    assert f"Command {ROBOT_BIN} is not executable" in missing.stdout + missing.stderr


def test_systemd_analyze_security_exposure_is_at_most_4_5() -> None:
    result = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", f"--threshold={int(MAX_EXPOSURE * 10)}", str(UNIT)],
        capture_output=True, text=True, timeout=60,
    )
    match = re.search(r"Overall exposure level for robot\.service: (\d+\.\d)", result.stdout)
    assert match, result.stdout + result.stderr
    assert float(match.group(1)) <= MAX_EXPOSURE
    assert result.returncode == 0, result.stderr  # --threshold: above it the command fails


# -- what the firmware relies on ----------------------------------------------------------------


def test_notify_watchdog_and_restart() -> None:
    assert value("Type") == "notify"
    assert value("NotifyAccess") == "main"
    assert value("WatchdogSec") == f"{check.SERVICE_WATCHDOG_S:g}s"
    # the loop's default watchdog task pings often enough for it (sd_watchdog_enabled: twice per period)
    assert 1 / load_config(None).loop.watchdog_hz <= check.SERVICE_WATCHDOG_S / 2
    assert value("Restart") == "on-failure"
    assert int(value("StartLimitBurst", "Unit")) >= 1
    assert value("StartLimitIntervalSec", "Unit")
    assert value("KillSignal") == "SIGTERM"


def test_commands_are_the_robot_subcommands_on_the_same_configs() -> None:
    parser = _Parser(prog="robot")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    check_command.register(sub)
    motors_off.register(sub)
    start, pre, post = (shlex.split(value(k)) for k in ("ExecStart", "ExecStartPre", "ExecStopPost"))
    assert start[:2] == [ROBOT_BIN, "run"]
    assert pre[:2] == [ROBOT_BIN, "check"] and post[:2] == [ROBOT_BIN, "motors-off"]
    configs = ["--config", "/etc/robot/robot.toml", "--config", "/var/lib/robot/calibration.toml"]
    assert start[2:] == pre[2:] == post[2:] == configs
    assert parser.parse_args(pre[1:]).func is check_command.run
    assert parser.parse_args(post[1:]).func is motors_off.run


def test_user_groups_and_folders() -> None:
    assert value("User") == "robot" and value("Group") == "robot"
    assert {"gpio", "video", "dialout"} <= set(value("SupplementaryGroups").split())
    env = environment()
    assert value("CacheDirectory") == "robot" and env["NUMBA_CACHE_DIR"] == "/var/cache/robot/numba"
    assert value("RuntimeDirectory") == "robot" and env["LG_WD"] == "/run/robot"
    assert env["GPIOZERO_PIN_FACTORY"] == "lgpio"
    assert "robot" in value("StateDirectory").split() and "/var/lib/robot/runs" in value("ReadWritePaths").split()
    # group robot (the operators) reaches the socket: the folder must be searchable by the group
    assert int(value("RuntimeDirectoryMode"), 8) & 0o050 == 0o050
    cfg = load_config(None).service
    assert Path(cfg.socket_path).parent == Path("/run/robot") == Path(cfg.lock_path).parent
    assert cfg.runs_dir == "/var/lib/robot/runs" and cfg.socket_group == "robot"


def test_hardening_directives() -> None:
    expected = {
        "ProtectSystem": "strict", "ProtectHome": "yes", "PrivateTmp": "yes", "NoNewPrivileges": "yes",
        "CapabilityBoundingSet": "", "ProtectKernelTunables": "yes", "ProtectKernelModules": "yes",
        "ProtectKernelLogs": "yes", "ProtectControlGroups": "yes", "ProtectHostname": "yes",
        "LockPersonality": "yes", "RestrictRealtime": "yes", "RestrictSUIDSGID": "yes",
        "RestrictNamespaces": "yes", "SystemCallArchitectures": "native", "SystemCallFilter": "@system-service",
        "UMask": "0027", "IPAddressDeny": "any", "PrivateNetwork": "yes", "DevicePolicy": "closed",
    }
    assert {key: value(key) for key in expected} == expected
    assert set(value("RestrictAddressFamilies").split()) <= {"AF_UNIX", "AF_NETLINK"}


def test_nothing_that_hides_the_devices_or_breaks_numba() -> None:
    keys = {key for _, key, _ in unit_entries()}
    assert not keys & {"MemoryDenyWriteExecute", "PrivateDevices", "ProtectClock", "PrivateUsers", "ProcSubset"}
    allowed = {entry.split()[0] for entry in values("DeviceAllow")}
    # lgpio, libcamera (media controller, V4L2 video and sub-devices, DMA heaps), the UARTs
    assert {"char-gpiochip", "char-media", "char-video4linux", "char-dma_heap", "char-ttyAMA", "char-ttyS"} <= allowed
    assert all(entry.split()[1] == "rw" for entry in values("DeviceAllow"))


# -- ExecStopPost: robot motors-off -------------------------------------------------------------


def parse_motors_off(argv: list[str]) -> argparse.Namespace:
    parser = _Parser(prog="robot")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    motors_off.register(sub)
    return parser.parse_args(["motors-off", *argv])


def gpio_config(tmp_path: Path) -> Path:
    path = tmp_path / "robot.toml"
    path.write_text('[drivers]\nmotors = "gpio"\nleft_motor_pins = [17, 18]\nright_motor_pins = [22, 27]\n')
    return path


def test_motor_pins_left_high_by_a_dead_process_are_driven_low(mock_factory: MockFactory) -> None:
    pins = (17, 18, 22, 27)
    for number in (17, 22):  # what a killed process leaves: two bridge inputs still high
        pin = mock_factory.pin(number)
        pin.function = "output"
        pin.state = True
    levels = motors_off.gpio_pins_low(pins, hold_s=0.01, pin_factory=mock_factory)
    assert levels == dict.fromkeys(pins, 0)
    for number in (17, 22):
        states = [s.state for s in mock_factory.pin(number).states]
        assert states[-2:] == [True, False]  # high until motors-off drove it low
    # released afterwards: gpiozero turns the pins back into inputs
    assert {mock_factory.pin(n).function for n in pins} == {"input"}


def test_motors_off_command_uses_gpiozeros_default_factory(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("GPIOZERO_PIN_FACTORY", "mock")  # as the unit's GPIOZERO_PIN_FACTORY=lgpio does
    monkeypatch.setattr(Device, "pin_factory", None)
    try:
        status = motors_off.run(parse_motors_off(["--config", str(gpio_config(tmp_path)), "--hold", "0"]))
        factory = Device.pin_factory
        assert isinstance(factory, MockFactory)
        assert {factory.pin(n).function for n in (17, 18, 22, 27)} == {"input"}
        assert [s.state for s in factory.pin(27).states][-1] is False
    finally:
        if Device.pin_factory is not None:
            Device.pin_factory.close()
    assert status == 0
    assert capsys.readouterr().out == "motors-off: GPIO 17, 18, 22, 27 driven low, held 0 s and released\n"


def test_a_pin_that_cannot_be_claimed_is_named_and_the_others_still_go_low(mock_factory: MockFactory) -> None:
    from gpiozero import DigitalOutputDevice

    holder = DigitalOutputDevice(18, initial_value=True, pin_factory=mock_factory)  # held by someone else
    try:
        with pytest.raises(motors_off.MotorsNotStopped, match=r"^GPIO18: "):
            motors_off.gpio_pins_low((17, 18, 22), hold_s=0.0, pin_factory=mock_factory)
    finally:
        holder.close()
    assert [s.state for s in mock_factory.pin(17).states][-1] is False
    assert [s.state for s in mock_factory.pin(22).states][-1] is False


def test_no_pin_factory_fails_with_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setenv("GPIOZERO_PIN_FACTORY", "lgpio")
    monkeypatch.setattr(Device, "pin_factory", None)
    monkeypatch.setitem(sys.modules, "lgpio", None)
    status = motors_off.run(parse_motors_off(["--config", str(gpio_config(tmp_path))]))
    err = capsys.readouterr().err
    assert status == 1
    assert err.startswith("robot: error: motors-off: GPIO 17, 18, 22, 27: gpiozero has no pin factory: ")
    assert err.count("\n") == 1


def test_serial_controller_gets_the_stop_frame() -> None:
    async def scenario() -> None:
        # a long heartbeat timeout: the stop must come from motors-off, not the controller's watchdog
        with FakeMotorController(heartbeat_timeout_s=10.0) as controller:
            controller.start()
            # a process that drove the wheels and died without stopping them
            dead = serial.serial_for_url(controller.port, baudrate=115200, timeout=0)
            dead.write(mp.encode_drive(1, 600, 600))
            dead.close()
            await eventually(lambda: controller.wheels == (0.6, 0.6))
            cfg = load_config(None, overrides={"drivers.motors": "serial", "drivers.serial_url": controller.port})
            done = await asyncio.to_thread(motors_off.motors_off, cfg, hold_s=0.0, timeout_s=1.0)
            assert done == f"stop acknowledged by the controller on {controller.port}"
            assert controller.wheels == (0.0, 0.0)
            assert controller.received["Stop"] >= 1 and controller.watchdog_trips == 0

    run(scenario())


def test_silent_serial_controller_fails_naming_the_port() -> None:
    async def scenario() -> None:
        with FakeMotorController() as controller:
            controller.start()
            controller.mute = True  # obeys frames, never answers
            with pytest.raises(motors_off.MotorsNotStopped, match="did not confirm the stop") as info:
                await asyncio.to_thread(motors_off.serial_stop, controller.port, baudrate=115200, timeout_s=0.1)
            assert controller.port in str(info.value)

    run(scenario())


def test_missing_serial_port_fails(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    config = tmp_path / "serial.toml"
    config.write_text('[drivers]\nmotors = "serial"\nserial_url = "/dev/ttyNOPE"\n')
    status = motors_off.run(parse_motors_off(["--config", str(config), "--timeout", "0.1"]))
    err = capsys.readouterr().err
    assert status == 1 and "'/dev/ttyNOPE'" in err and err.count("\n") == 1


def test_sim_motors_need_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    config = tmp_path / "sim.toml"
    config.write_text('[drivers]\nmotors = "sim"\n')
    assert motors_off.run(parse_motors_off(["--config", str(config)])) == 0
    assert capsys.readouterr().out == "motors-off: motors are 'sim': nothing to stop\n"


def test_bad_config_and_flags_are_usage_errors(tmp_path: Path) -> None:
    config = tmp_path / "bad.toml"
    config.write_text('[drivers]\nmotors = "gpoi"\n')
    with pytest.raises(ConfigError, match=r"`drivers.motors` must be one of .* got 'gpoi' \(did you mean 'gpio'\?\)"):
        motors_off.run(parse_motors_off(["--config", str(config)]))
    with pytest.raises(UsageError, match=r"`--timeout` must be a number of seconds in \(0, 5\]; got '0'"):
        parse_motors_off(["--timeout", "0"])
    with pytest.raises(UsageError, match=r"`--hold` must be a number of seconds in \[0, 5\]; got 'nan'"):
        parse_motors_off(["--hold", "nan"])
