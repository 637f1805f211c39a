"""The session config: defaults, validation messages, overrides, TOML round trip."""

import pytest

import hil_config.schema as C
def test_empty_file_is_the_defaults():
    assert C.loads("") == C.Config() == C.load(None)


def test_dump_is_valid_toml_of_the_same_config():
    cfg = C.with_overrides(C.Config(), {"link.delay_ms": 10, "controller.kp": [1, 2, 3, 4, 5, 6],
                                        "scenario.q0": "qr"})
    assert C.loads(C.dumps(cfg)) == cfg


@pytest.mark.parametrize("text,message", [
    ("[controler]\nkp = 1", "unknown config key 'controler'; did you mean 'controller'?"),
    ("[controller]\nkpp = 1", "unknown config key 'controller.kpp'; did you mean 'controller.kp'?"),
    ("[link]\nwire = 'udp'", "link.wire = 'udp': expected one of 'raw', 'framed'"),
    ("[link]\nport = 70000", "link.port = 70000: expected a value <= 65535"),
    ("[controller]\nperiod_s = -1", "controller.period_s = -1.0: expected a value > 0 s"),
    ("[controller]\nkp = [1, 'a']", "controller.kp = [1, 'a']: expected a number or a list of numbers"),
    ("[plant]\ntakeover = 1", "plant.takeover = 1: expected true or false"),
    ("[controller.safety]\nestop_ramp_ms = 9", "estop_ramp_ms = 9.0: expected a value <= 5 ms"),
    ("[scenario]\nwaypoints = []", "scenario.waypoints = []: expected a non-empty list of poses"),
    ("link = 3", "[link] must be a table of keys"),
    ("[link\n", "is not valid TOML"),
])
def test_bad_keys_and_values_name_the_key_and_the_accepted_values(text, message):
    with pytest.raises(C.ConfigError) as ei:
        C.loads(text)
    assert message in str(ei.value)


def test_missing_file_says_what_to_do(tmp_path):
    with pytest.raises(C.ConfigError, match="does not exist; pass an existing file"):
        C.load(tmp_path / "none.toml")


def test_override_one_joint_of_a_per_joint_key():
    cfg = C.with_overrides(C.Config(), {"controller.torque_limit_nm[2]": 100}, n_joints=6)
    assert cfg.controller.torque_limit_nm == (150.0, 100.0, 150.0, 150.0, 150.0, 150.0)
    cfg = C.with_overrides(C.Config(), {"controller.kp[2]": 120}, 6,
                           {"controller.kp": [100, 150, 80, 40, 30, 20]})
    assert cfg.controller.kp == (100.0, 120.0, 80.0, 40.0, 30.0, 20.0)


@pytest.mark.parametrize("key,message", [
    ("controller.torque_limit_nm[9]", "joint 9 is out of range 1..6"),
    ("controller.period_s[1]", "is not a per-joint key"),
    ("controller", "names a section"),
    ("nope.x", "unknown config key 'nope'"),
    ("controller.kp[2]", "has no value to start from"),
])
def test_bad_overrides(key, message):
    with pytest.raises(C.ConfigError, match=message):
        C.with_overrides(C.Config(), {key: 1}, n_joints=6)


def test_joint_vector_resolution():
    assert C.joint_vector(2.0, 3, "k") == (2.0, 2.0, 2.0)
    assert C.joint_vector(None, 2, "k", (1, 2)) == (1.0, 2.0)
    with pytest.raises(C.ConfigError, match="k has 2 values, but the robot has 3 joints"):
        C.joint_vector((1.0, 2.0), 3, "k")
    with pytest.raises(C.ConfigError, match="k is unset and the robot description has no default"):
        C.joint_vector(None, 3, "k")


def test_parse_value_reads_toml_or_falls_back_to_text():
    assert C.parse_value("120") == 120
    assert C.parse_value("[1, 2]") == [1, 2]
    assert C.parse_value("true") is True
    assert C.parse_value("framed") == "framed"
