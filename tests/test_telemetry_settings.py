"""telemetry config section, zenoh config building, key helpers, command validation and state rules."""
from __future__ import annotations

import json

import pytest

from rtctrl import config
from rtctrl.command_rules import VERBS, refusal
from rtctrl.errors import CommandError, ConfigError, RtctrlError, TelemetryError
from rtctrl.telemetry.commands import MAX_PAYLOAD, validate
from rtctrl.telemetry.session import Keys, client_config, daemon_config, robot_name


@pytest.mark.parametrize("override, key", [
    ("telemetry.name=pk/m", "telemetry.name"),
    ("telemetry.name=*", "telemetry.name"),
    ("telemetry.name=''", "telemetry.name"),
    ("telemetry.listen=[127.0.0.1:7447]", "telemetry.listen[0]"),
    ("telemetry.connect=[tcp/10.0.0.2:7447, bogus]", "telemetry.connect[1]"),
    ("telemetry.mode=router", "telemetry.mode"),
    ("telemetry.command_verbs=[enable, enable]", "telemetry.command_verbs"),
    ("telemetry.command_verbs=[launch]", "telemetry.command_verbs[0]"),
    ("telemetry.ring_capacity=8", "telemetry.ring_capacity"),
    ("telemetry.status_period=0", "telemetry.status_period"),
])
def test_bad_values_name_their_key(override, key):
    with pytest.raises(ConfigError) as err:
        config.load(None, [override])
    assert err.value.key == key


def test_defaults_are_local_and_safe():
    t = config.default().telemetry
    assert t.listen == ("tcp/127.0.0.1:7447",) and t.connect == () and t.mode == "peer"
    assert not t.multicast_scouting and not t.gossip_scouting and not t.commands
    zc = json.loads(str(daemon_config(t)))
    assert zc["mode"] == "peer" and zc["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert zc["scouting"]["multicast"]["enabled"] is False and zc["scouting"]["gossip"]["enabled"] is False


def test_client_config_connects_to_the_daemon():
    t = config.load(None, ["telemetry.listen=[tcp/0.0.0.0:7500]"]).telemetry
    zc = json.loads(str(client_config(t)))
    assert zc["connect"]["endpoints"] == ["tcp/127.0.0.1:7500"]      # wildcard listen -> loopback
    assert zc["listen"]["endpoints"] == []
    zc = json.loads(str(client_config(t, connect=["tcp/127.0.0.1:9"])))
    assert zc["connect"]["endpoints"] == ["tcp/127.0.0.1:9"]


def test_zenoh_config_file_errors(tmp_path):
    t = config.load(None, [f"telemetry.zenoh_config={tmp_path / 'missing.json5'}"]).telemetry
    with pytest.raises(TelemetryError, match="telemetry.zenoh_config: zenoh config file not found"):
        daemon_config(t)
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    t = config.load(None, [f"telemetry.zenoh_config={bad}"]).telemetry
    with pytest.raises(TelemetryError, match="invalid zenoh config"):
        daemon_config(t)


def test_shipped_acl_config_parses():
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "config" / "zenoh-acl.json5"
    t = config.load(None, [f"telemetry.zenoh_config={path}"]).telemetry
    zc = json.loads(str(daemon_config(t)))
    assert zc["access_control"]["enabled"] is True and zc["access_control"]["default_permission"] == "deny"


def test_keys_and_names():
    k = Keys("alpha")
    assert (k.telemetry, k.alive, k.cmd("stop")) == ("rtctrl/alpha/telemetry", "rtctrl/alpha/alive",
                                                      "rtctrl/alpha/cmd/stop")
    assert robot_name("rtctrl/beta/status") == "beta"
    with pytest.raises(TelemetryError) as err:
        robot_name("other/beta/status")
    assert isinstance(err.value, RtctrlError)


def test_validate_accepts_and_rejects():
    assert validate("rtctrl/pkm/cmd/stop", b"", "pkm", VERBS) == "stop"
    assert validate("rtctrl/pkm/cmd/stop", b' {"client": "ui", "reason": "done"} ', "pkm", VERBS) == "stop"
    for key, payload in [("rtctrl/other/cmd/stop", b""), ("rtctrl/pkm/cmd/stop", b"x" * (MAX_PAYLOAD + 1))]:
        with pytest.raises(CommandError) as err:
            validate(key, payload, "pkm", VERBS)
        assert isinstance(err.value, RtctrlError) and isinstance(err.value, ValueError)


def test_state_rules():
    """rtctrl.command_rules.refusal: each verb in each state (expected values from the table in the docs of
    rtctrl.telemetry.commands)."""
    expected_ok = {("enable", "INACTIVE"), ("disable", "ACTIVE"), ("start_trajectory", "ACTIVE"),
                   ("fault_reset", "FAULT")} | {("stop", s) for s in ("UNCONFIGURED", "INACTIVE", "ACTIVE",
                                                                         "FAULT", "SHUTDOWN")}
    for verb in VERBS:
        for state in ("UNCONFIGURED", "INACTIVE", "ACTIVE", "FAULT", "SHUTDOWN"):
            why = refusal(verb, state, False)
            assert (why is None) == ((verb, state) in expected_ok), (verb, state, why)
            if why is not None:
                assert verb in why and state in why
    assert "already running" in refusal("start_trajectory", "ACTIVE", True)
    assert refusal("stop", "ACTIVE", True) is None
