"""edge-run's configuration: defaults, TOML, overrides and errors that name the key."""

from __future__ import annotations

import pytest

from runtime.config import CAPS, load_config
from runtime.errors import ConfigError


def test_defaults_fit_an_f1tenth_car():
    config = load_config()
    assert config.vesc.port == "/dev/sensors/vesc" and config.vesc.baud == 115200
    assert (config.steering.servo_gain, config.steering.servo_offset) == (-1.2135, 0.5304)
    assert (config.steering.servo_min, config.steering.servo_max) == (0.15, 0.85)
    assert config.safety.stale_ms == 100 and config.camera.fps == 30


def test_the_shipped_car_toml_is_valid_and_complete():
    import dataclasses
    import tomllib

    config = load_config("runtime/deploy/car.toml")
    assert config.model.path == "/opt/edge/model.onnx" and config.safety.require_arm
    from edge.sim.settings import SimSettings, sim_settings

    written = tomllib.loads(open("runtime/deploy/car.toml").read())
    for section in dataclasses.fields(config):
        settings = getattr(config, section.name)
        if isinstance(settings, dict):  # [sim]: the simulator's, which it checks itself
            assert section.name == "sim" and sim_settings(config) is not None
            settings = SimSettings()
        keys = {f.name for f in dataclasses.fields(settings)}
        assert set(written[section.name]) == keys, section.name


def test_toml_then_overrides(tmp_path):
    path = tmp_path / "car.toml"
    path.write_text('[speed]\nmode = "erpm"\nspeed_m_s = 0.8\n[camera]\nfps = 60\n')
    config = load_config(path, {"camera.fps": None, "speed.speed_m_s": 0.6})
    assert config.speed.mode == "erpm" and config.camera.fps == 60 and config.speed.speed_m_s == 0.6


@pytest.mark.parametrize(
    "text,message",
    [
        (
            "[speed]\nduty = 0.3\n",
            "speed.duty = 0.3 is out of range; allowed 0 … 0.2 (set by safety.max_duty",
        ),
        (
            "[speed]\nduty = -0.1\n",
            "speed.duty = -0.1 is out of range; allowed 0 … 0.2 (set by safety.max_duty and "
            "speed.allow_reverse)",
        ),
        (
            "[speed]\nmode = 'erpm'\nspeed_m_s = 4.0\n",
            "speed.speed_m_s = 4.0 is out of range; allowed 0 … 3 (set by safety.max_speed_m_s",
        ),
        ("[safety]\nstale_ms = 500\n", "safety.stale_ms = 500 is out of range; allowed 33.33 … 200"),
        (
            "[safety]\nstale_ms = 100\n[camera]\nfps = 6\ntimeout_ms = 500\n",
            "safety.stale_ms = 100 is out of range; allowed 166.7 … 200",
        ),
        ("[camera]\ntimeout_ms = 20\n", "camera.timeout_ms = 20 is out of range; allowed 33.33 … 5000"),
        ("[teleop]\nstale_ms = 10\n", "teleop.stale_ms = 10 is out of range; allowed 33.33 … 300"),
        ("[steering]\nservo_gain = 0.0\n", "steering.servo_gain = 0 would never steer"),
        (
            "[steering]\nservo_offset = 0.9\n",
            "steering.servo_offset = 0.9 is out of range; allowed 0.15 … 0.85",
        ),
        ("[speed]\nstop = 'skid'\n", "speed.stop = 'skid' is not allowed; choose one of coast, brake"),
        ("[safety]\nmax_duty = 1.5\n", "safety.max_duty = 1.5 is out of range; allowed 0 … 0.35"),
        ("[camera]\nfps = 45\n", "camera.fps = 45 is not allowed; choose one of 6, 15, 30, 60, 90"),
        ("[camera]\nframe_rate = 30\n", "unknown config key camera.frame_rate"),
        ("[engine]\nx = 1\n", "unknown config section [engine]"),
        ('[speed]\nduty = "fast"\n', "speed.duty = 'fast': expected a float"),
        (
            "[steering]\nservo_min = 0.9\n",
            "steering.servo_max = 0.85 is out of range; allowed 0.9 … 1",
        ),
        ("[camera]\nsource = 'bag'\n", "camera.bag: give the recording"),
        ("speed = 3\n", "'speed' must be a [section]"),
        ("[speed\n", "not valid TOML"),
    ],
)
def test_errors_name_the_key_the_value_and_what_is_allowed(tmp_path, text, message):
    path = tmp_path / "car.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as error:
        load_config(path)
    assert message in str(error.value)


def test_reverse_and_faster_speeds_need_their_own_keys():
    config = load_config(None, {"speed.allow_reverse": True, "speed.duty": -0.1})
    assert config.speed.duty == -0.1
    config = load_config(None, {"safety.max_duty": 0.3, "speed.duty": 0.3})
    assert config.speed.duty == 0.3


@pytest.mark.parametrize(
    ("overrides", "cap"),
    [
        ({"speed.erpm_per_m_s": 100_000.0, "speed.speed_m_s": 0.1}, "erpm_per_m_s"),  # 21× F1TENTH's
        ({"safety.max_duty": 1.0}, "max_duty"),
        ({"teleop.stale_ms": 0}, "teleop_stale_ms"),  # the dead-man's timeout off
        ({"teleop.stale_ms": 5000}, "teleop_stale_ms"),
        # Within each cap, 3 m/s × 10,000 ERPM per m/s is 30,000 ERPM: 6.5 m/s on an F1TENTH car.
        ({"safety.max_speed_m_s": 3.0, "speed.speed_m_s": 3.0, "speed.erpm_per_m_s": 10_000.0}, "max_erpm"),
    ],
)
def test_limits_past_the_caps_need_that_cap_named_with_a_reason(overrides, cap):
    with pytest.raises(ConfigError, match=f"past this one only with safety.beyond_caps.{cap}"):
        load_config(None, overrides)
    other = next(name for name in CAPS if name != cap)
    with pytest.raises(ConfigError, match="the caps of docs/car.md"):  # another cap lifted lifts not this one
        load_config(None, {**overrides, "safety.beyond_caps": {other: "a race track"}})
    reason = {cap: "a race track, marshals at the fence"}
    assert load_config(None, {**overrides, "safety.beyond_caps": reason}).safety.beyond_caps == reason


@pytest.mark.parametrize(
    ("beyond", "says"),
    [
        ("a race track", "names each cap it lifts with its reason"),  # the old form lifted them all
        ({"everything": "why not"}, "no cap named everything"),
        ({"max_duty": ""}, "say why this car goes past it"),
    ],
)
def test_beyond_caps_must_name_real_caps_each_with_a_reason(beyond, says):
    with pytest.raises(ConfigError, match=says):
        load_config(None, {"safety.beyond_caps": beyond})


def test_a_battery_check_without_values_to_check_is_refused():
    with pytest.raises(ConfigError, match="vesc.min_voltage = 9.9 needs the VESC's values"):
        load_config(None, {"vesc.min_voltage": 9.9, "vesc.values_hz": 0.0})
    with pytest.raises(ConfigError, match="vesc.values_stale_ms = 300 is out of range"):
        load_config(None, {"vesc.values_hz": 5.0, "vesc.values_stale_ms": 300})  # under two periods
    assert load_config(None, {"vesc.min_voltage": 9.9}).vesc.values_stale_ms == 1000


def test_missing_config_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match="nope.toml: no such config file"):
        load_config(tmp_path / "nope.toml")


def test_arm_from_the_network_needs_the_page_over_https():
    with pytest.raises(ConfigError, match="reaches beyond this computer, but the page is plain HTTP"):
        load_config(None, {"dashboard.arm_from": ["127.0.0.0/8", "192.168.1.0/24"]})
    assert load_config(None, {"dashboard.arm_from": ["127.0.0.0/8", "::1/128"]})


def test_a_retired_setting_is_refused_with_what_took_its_place(tmp_path):
    path = tmp_path / "car.toml"
    path.write_text("[teleop]\nmax_steering_rad = 0.34\n")
    with pytest.raises(ConfigError, match=r"teleop.max_steering_rad is gone: .*steering.servo_\*.*remove it"):
        load_config(path)
