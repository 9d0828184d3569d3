"""The rig TOML (hardware/rospo/config.py): the shipped files, defaults, every class of bad input
with its one-line message, and the deploy/ files around it (Zenoh JSON5, install script)."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
from pathlib import Path

import pytest

from hardware.rospo import esc_protocol as ep
from hardware.rospo.config import (
    RigConfigError,
    load_rig_config,
    parse_rig_config,
)
from hardware.rospo.config_toml import rig_config_to_toml

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
ROSPO_TOML = DEPLOY / "rig" / "rospo.toml"
EMULATED_TOML = DEPLOY / "rig" / "emulated.toml"

MINIMAL = """
[esc]
port = "/dev/ttyUSB0"
[servo]
port = "/dev/ttyACM0"
[mocap]
server = "192.168.1.10"
up_axis = "z"
platform = 1
[platform]
turret_offsets_m = [[0.4, 0.0], [0.0, 0.4], [-0.4, 0.0], [0.0, -0.4]]
"""


def write(tmp_path: Path, text: str, name: str = "rig.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def edited(text: str, section: str, line: str) -> str:
    """``text`` with ``line`` added at the top of ``[section]`` (appended if absent)."""
    header = f"[{section}]\n"
    if header in text:
        return text.replace(header, header + line + "\n", 1)
    return text + "\n" + header + line + "\n"


# ------------------------------------------------------------------ good files


def test_the_lab_file_loads_with_the_thesis_numbers() -> None:
    cfg = load_rig_config(ROSPO_TOML)
    assert cfg.source == str(ROSPO_TOML)
    assert cfg.esc.motors == (1, 2, 3, 4) and cfg.n_agents == 4
    assert cfg.platform.thrust_coefficient == 6.5e-4
    assert cfg.platform.speed_limits_hz == (16.0, 90.0)
    assert cfg.platform.mass_kg == 5.35 and cfg.platform.inertia_kg_m2 == 0.6156
    # turrets 39-42 cm from the CoM (thesis table 3.1)
    radii = sorted(round(math.hypot(x, y), 2) for x, y in cfg.platform.turret_offsets_m)
    assert radii == [0.39, 0.41, 0.41, 0.42]
    assert cfg.mocap.turrets == ("turret1", "turret2", "turret3", "turret4")
    assert cfg.safety.command_timeout_s == 0.5 and cfg.safety.mocap_timeout_s == 0.2
    assert cfg.servo_config().silence_timeout_s == cfg.safety.servo_timeout_s == 0.5
    assert not cfg.emulate.enabled and not cfg.needs_emulated_devices()
    assert cfg.servo.zero_offsets_rad[0] == pytest.approx(math.radians(65.0))


def test_the_emulated_file_asks_for_emulated_devices() -> None:
    cfg = load_rig_config(EMULATED_TOML)
    assert cfg.emulate.enabled and cfg.needs_emulated_devices()
    assert cfg.esc.port == cfg.servo.port == "emulated"
    assert cfg.mocap.command_port == 0 and cfg.mocap.up_axis == "y"
    resolved = cfg.with_endpoints("/dev/pts/7", "/dev/pts/8", "127.0.0.1", 40000)
    assert not resolved.needs_emulated_devices()
    assert resolved.platform == cfg.platform  # the lab's platform, emulated
    assert load_rig_config(ROSPO_TOML).platform == cfg.platform


def test_defaults_of_a_minimal_file(tmp_path: Path) -> None:
    cfg = load_rig_config(write(tmp_path, MINIMAL))
    assert cfg.esc.baud == 500_000 and cfg.esc.motor_data_hz == 100.0
    assert cfg.servo.baud == 115_200 and cfg.servo.channels == (1, 2, 3, 4)
    assert cfg.servo.zero_offsets_rad == (0.0,) * 4
    assert cfg.servo.limits_rad == ((-math.pi / 2, math.pi / 2),) * 4
    assert (cfg.mocap.mode, cfg.mocap.command_port, cfg.mocap.data_port) == ("unicast", 1510, 1511)
    assert cfg.mocap.turrets == () and cfg.mocap.natnet_version is None
    assert cfg.safety.max_speed_hz == 90.0 and cfg.safety.ramp_up_s == 3.0
    assert not cfg.emulate.enabled


def test_derived_session_configs(tmp_path: Path) -> None:
    text = edited(edited(MINIMAL, "safety", "max_speed_hz = 70"), "servo",
                  "channels = [4, 3, 2, 1]\nlimits_deg = [[-10, 10], [-20, 20], [-30, 30], [-40, 40]]")
    cfg = load_rig_config(write(tmp_path, text))
    esc = cfg.esc_config()
    assert isinstance(esc, ep.EscConfig)
    assert esc.speed_limits_hz == (16.0, 70.0) and esc.motor_period_us == 10_000
    servo = cfg.servo_config()
    # agent 1 drives channel 4: its limits land in slot 4
    assert servo.limits_rad[3] == pytest.approx((math.radians(-10), math.radians(10)))
    assert servo.limits_rad[0] == pytest.approx((math.radians(-40), math.radians(40)))
    mocap = cfg.mocap_config()
    assert (mocap.server, mocap.command_port, mocap.mode) == ("192.168.1.10", 1510, "unicast")


def test_fewer_agents_and_names_or_ids(tmp_path: Path) -> None:
    text = MINIMAL.replace('port = "/dev/ttyUSB0"', 'port = "/dev/ttyUSB0"\nmotors = [3, 1]')
    text = text.replace("turret_offsets_m = [[0.4, 0.0], [0.0, 0.4], [-0.4, 0.0], [0.0, -0.4]]",
                        "turret_offsets_m = [[0.4, 0.0], [-0.4, 0.0]]")
    text = edited(text, "mocap", 'turrets = ["left", 7]')
    cfg = load_rig_config(write(tmp_path, text))
    assert cfg.n_agents == 2 and cfg.servo.channels == (1, 2)
    assert cfg.mocap.turrets == ("left", 7)


def test_round_trip_through_toml(tmp_path: Path) -> None:
    for source in (ROSPO_TOML, EMULATED_TOML):
        cfg = load_rig_config(source)
        again = load_rig_config(write(tmp_path, rig_config_to_toml(cfg), source.name))
        assert again.esc == cfg.esc and again.mocap == cfg.mocap
        assert again.platform.turret_offsets_m == cfg.platform.turret_offsets_m
        assert again.safety == cfg.safety
        assert again.emulate.natnet_version == cfg.emulate.natnet_version
        assert again.servo.zero_offsets_rad == pytest.approx(cfg.servo.zero_offsets_rad, abs=1e-12)
        assert again.emulate.orientation_noise_rad == pytest.approx(
            cfg.emulate.orientation_noise_rad, rel=1e-9)


# ------------------------------------------------------------------ bad input, one line each


BAD = [
    # (what is changed, the message must contain)
    (lambda t: t + "\n[escs]\nport = 1\n", "[escs]: unknown section"),
    (lambda t: t.replace("[servo]\nport", "[servo]\nprot = 1\nport"), "[servo] prot: unknown key"),
    (lambda t: t.replace('[mocap]\nserver = "192.168.1.10"\n', "[mocap]\n"),
     "[mocap] server: missing (required)"),
    (lambda t: t.replace("[platform]\n", "[plat]\n"), "[plat]: unknown section"),
    (lambda t: t.replace('up_axis = "z"', 'up_axis = "x"'), "[mocap] up_axis: must be one of"),
    (lambda t: edited(t, "esc", "baud = 9600"), "[esc] baud: must be one of"),
    (lambda t: edited(t, "esc", 'baud = "fast"'), "[esc] baud"),
    (lambda t: edited(t, "esc", "baud = true"), "[esc] baud"),
    (lambda t: edited(t, "esc", "motors = [1, 1, 2, 3]"), "[esc] motors: ids must be distinct"),
    (lambda t: edited(t, "esc", "motors = [1, 2, 3, 9]"), "[esc] motors: must be in [1, 8]"),
    (lambda t: edited(t, "esc", "motors = []"), "[esc] motors: needs at least one"),
    (lambda t: edited(t, "esc", "motors = [1, 2, 3, 4, 5]"), "[esc] motors: at most 4 agents"),
    (lambda t: edited(t, "esc", 'motors = ["1", 2, 3, 4]'), "[esc] motors: must be an integer"),
    (lambda t: t.replace('port = "/dev/ttyUSB0"', "port = 3"), "[esc] port: must be a non-empty string"),
    (lambda t: edited(t, "servo", "baud = 115200.5"), "[servo] baud: must be an integer"),
    (lambda t: edited(t, "servo", "channels = [1, 2, 3]"), "[servo] channels: must have 4 entries"),
    (lambda t: edited(t, "servo", "channels = [1, 1, 2, 3]"), "[servo] channels: must be distinct"),
    (lambda t: edited(t, "servo", "limits_deg = [[-100, 90], [-90, 90], [-90, 90], [-90, 90]]"),
     "[servo] limits_deg: turret 1: [-100, 90]"),
    (lambda t: edited(t, "servo", "limits_deg = [[10, -10], [-90, 90], [-90, 90], [-90, 90]]"),
     "[servo] limits_deg: turret 1"),
    (lambda t: edited(t, "servo", "zero_offsets_deg = [0, 0, 0, nan]"),
     "[servo] zero_offsets_deg: must be finite"),
    (lambda t: edited(t, "mocap", 'mode = "broadcast"'), "[mocap] mode: must be one of"),
    (lambda t: edited(t, "mocap", "command_port = 70000"), "[mocap] command_port: must be in"),
    (lambda t: edited(t, "mocap", 'mode = "multicast"\ndata_port = 0'),
     "[mocap] data_port: multicast needs"),
    (lambda t: edited(t, "mocap", "turrets = [2, 3]"), "[mocap] turrets: must have 4 entries"),
    (lambda t: edited(t, "mocap", "turrets = [2, 3, 4, 1]"), "[mocap] turrets: platform and"),
    (lambda t: edited(t, "mocap", "turrets = [2, 3, 4, 2.5]"), "[mocap] turrets: a rigid body is"),
    (lambda t: edited(t, "mocap", 'natnet_version = "five"'), "[mocap] natnet_version: must be"),
    (lambda t: edited(t, "mocap", 'natnet_version = "5.0"'), "NatNet 5.0 is not supported"),
    (lambda t: t.replace("platform = 1", "platform = -1"), "[mocap] platform: a rigid body is"),
    (lambda t: edited(t, "platform", "thrust_coefficient = -1e-4"),
     "[platform] thrust_coefficient: must be > 0"),
    (lambda t: edited(t, "platform", "speed_limits_hz = [90, 16]"),
     "[platform] speed_limits_hz: need"),
    (lambda t: edited(t, "platform", "speed_limits_hz = 50"), "[platform] speed_limits_hz: must be"),
    (lambda t: edited(t, "platform", "mass_kg = 0"), "[platform] mass_kg: must be > 0"),
    (lambda t: edited(t, "platform", "com_offset_m = [0.1]"), "[platform] com_offset_m: must be"),
    (lambda t: t.replace("[[0.4, 0.0], [0.0, 0.4], [-0.4, 0.0], [0.0, -0.4]]", "[[0.4, 0.0]]"),
     "[platform] turret_offsets_m: must have 4 entries"),
    (lambda t: t.replace("[0.4, 0.0], [0.0, 0.4]", "[40, 0.0], [0.0, 0.4]"),
     "[platform] turret_offsets_m: [40, 0] is more than 5 m"),
    (lambda t: t.replace("[0.4, 0.0], [0.0, 0.4]", "[0.4], [0.0, 0.4]"),
     "[platform] turret_offsets_m: must be a list of [a, b] pairs"),
    (lambda t: edited(t, "safety", "command_timeout_s = 0"), "[safety] command_timeout_s: must be > 0"),
    (lambda t: edited(t, "safety", 'mocap_timeout_s = "0.2s"'), "[safety] mocap_timeout_s: must be a number"),
    (lambda t: edited(t, "safety", "max_speed_hz = 120"), "[safety] max_speed_hz: must be in (16, 90]"),
    (lambda t: edited(t, "emulate", 'enabled = "yes"'), "[emulate] enabled: must be true or false"),
    (lambda t: edited(t, "emulate", "position_noise_m = -1"), "[emulate] position_noise_m: must be in"),
    (lambda t: t.replace('port = "/dev/ttyUSB0"', 'port = "emulated"'),
     "[esc] port: 'emulated' needs [emulate] enabled = true"),
    (lambda t: edited(t, "mocap", "command_port = 0"),
     "[mocap] command_port: 0 (the emulated Motive's port) needs [emulate] enabled = true"),
    (lambda t: "safety = 3\n" + t, "safety: must be a [safety] table"),
]


@pytest.mark.parametrize(("change", "message"), BAD, ids=[m for _, m in BAD])
def test_bad_input_is_one_clear_line(tmp_path: Path, change, message: str) -> None:
    path = write(tmp_path, change(MINIMAL))
    with pytest.raises(RigConfigError) as info:
        load_rig_config(path)
    text = str(info.value)
    assert message in text
    assert text.startswith(f"{path}: ") and "\n" not in text


def test_missing_sections_and_unreadable_files(tmp_path: Path) -> None:
    for name in ("esc", "servo", "mocap", "platform"):
        data = {"esc": {}, "servo": {}, "mocap": {}, "platform": {}}
        del data[name]
        with pytest.raises(RigConfigError, match=rf"^x\.toml: \[{name}\]: missing section$"):
            parse_rig_config(data, "x.toml")
    with pytest.raises(RigConfigError, match="not valid TOML"):
        load_rig_config(write(tmp_path, "[esc\nport = 1"))
    with pytest.raises(RigConfigError, match="cannot read the rig configuration"):
        load_rig_config(tmp_path / "absent.toml")
    (tmp_path / "binary.toml").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(RigConfigError, match="cannot read"):
        load_rig_config(tmp_path / "binary.toml")


def test_the_error_is_a_value_error_for_the_hardware_process() -> None:
    # hardware/process.py turns ValueError / OSError from from_config into one line, exit 2
    assert issubclass(RigConfigError, ValueError)


# ------------------------------------------------------------------ the rest of deploy/


def test_zenoh_configs_are_valid_json5_for_zenoh() -> None:
    zenoh = pytest.importorskip("zenoh")
    router = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "router-odroid.json5"))
    assert '"router"' in router.get_json("mode")
    assert "0.0.0.0:7447" in router.get_json("listen/endpoints")
    peer = zenoh.Config.from_file(str(DEPLOY / "zenoh" / "lab-peer.json5"))
    assert '"peer"' in peer.get_json("mode")
    assert ":7447" in peer.get_json("connect/endpoints")
    for config in (router, peer):
        assert config.get_json("scouting/multicast/enabled") == "false"


def test_install_script_parses_and_its_dry_run_changes_nothing(tmp_path: Path) -> None:
    script = DEPLOY / "install-odroid.sh"
    bash = shutil.which("bash")
    if bash is None:
        pytest.skip("no bash on this machine")
    subprocess.run([bash, "-n", str(script)], check=True)
    env = {**os.environ, "ROSPO_ETC": str(tmp_path / "etc"), "ROSPO_PREFIX": str(tmp_path / "opt"),
           "ROSPO_STATE": str(tmp_path / "state"), "ROSPO_USER": "rospo-test-no-such-user"}
    out = subprocess.run([bash, str(script), "--dry-run"], capture_output=True, text=True,
                         env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    text = out.stdout
    for step in ("apt-get install", "python3-numpy", "--system-site-packages", "pip install",
                 "latency_timer", "systemctl daemon-reload", "useradd"):
        assert step in text, step
    assert "sed" in text and str(tmp_path / "opt") in text  # units get this installation's paths
    assert "--arm" not in text
    assert not any((tmp_path / d).exists() for d in ("etc", "opt", "state"))
    bad = subprocess.run([bash, str(script), "--frobnicate"], capture_output=True, text=True,
                         env=env, timeout=60)
    assert bad.returncode == 2 and "unknown option" in bad.stderr


def test_systemd_units_and_udev_rule_name_what_they_need() -> None:
    units = {p.name: p.read_text() for p in (DEPLOY / "systemd").glob("*.service")}
    assert {"rospo-zenohd.service", "rospo-agents.service", "rospo-hardware.service"} <= set(units)
    for name, text in units.items():
        assert "User=rospo" in text and "Restart=" in text, name
    assert "SupplementaryGroups=dialout" in units["rospo-agents.service"]
    for name, text in units.items():  # arming is never automatic
        assert not any("--arm" in line for line in text.splitlines()
                       if line.startswith("ExecStart")), name
    settings = [line for line in (DEPLOY / "systemd" / "agents.env").read_text().splitlines()
                if line and not line.startswith("#")]
    assert settings and not any("--arm" in line for line in settings)
    rule = (DEPLOY / "udev" / "99-rospo.rules").read_text()
    assert 'ATTR{latency_timer}="1"' in rule
    assert "rospo-esc" in rule and "rospo-servo" in rule
