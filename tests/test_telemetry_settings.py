"""telemetry config section, zenoh config building, key helpers, command validation and state rules."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from rtctrl import config
from rtctrl.command_rules import VERBS, refusal
from rtctrl.errors import CommandError, ConfigError, RtctrlError, TelemetryError
from rtctrl.telemetry.commands import (MAX_DEPTH, MAX_PAYLOAD, NONCE_MAX, NONCE_WINDOW, ReplayGuard, nesting_depth,
                                       validate)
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
    assert validate("rtctrl/pkm/cmd/stop", b'{"nonce": "0123456789abcdef"}', "pkm", VERBS).verb == "stop"
    req = validate("rtctrl/pkm/cmd/stop", b' {"client": "ui", "seq": 7, "reason": "done"} ', "pkm", VERBS)
    assert req == ("stop", {"client": "ui", "seq": 7, "reason": "done"})
    for key, payload, words in [
        ("rtctrl/other/cmd/stop", b'{"nonce": "0123456789abcdef"}', "not under"),
        ("rtctrl/pkm/cmd/stop", b"x" * (MAX_PAYLOAD + 1), "too large"),
        ("rtctrl/pkm/cmd/stop", b"", "replay protection"),                  # no nonce, no seq
        ("rtctrl/pkm/cmd/stop", b'{"client": "ui"}', "replay protection"),
        ("rtctrl/pkm/cmd/stop", b'{"seq": 3}', "needs a \"client\""),
        ("rtctrl/pkm/cmd/stop", b'{"client": "ui", "seq": 3.0}', "integer"),
        ("rtctrl/pkm/cmd/stop", b'{"client": "ui", "seq": -1}', "seq"),
        ("rtctrl/pkm/cmd/stop", b'{"nonce": "short"}', "nonce"),
        ("rtctrl/pkm/cmd/stop", b'{"nonce": "0123456789abcdef", "nonce": "0123456789abcdeg"}', "twice"),
        ("rtctrl/pkm/cmd/stop", b'{"client": "ui", "seq": NaN}', "not JSON"),
        ("rtctrl/pkm/cmd/stop", b"[" * 1024, "nested too deeply"),
        ("rtctrl/pkm/cmd/stop", b'{"reason": "[[[[[[[[[[", "nonce": "0123456789abcdef"', "not JSON"),
        ("rtctrl/pkm/cmd/stop", b'{"nonce": "\xff\xfe0123456789"}', "not UTF-8"),
    ]:
        with pytest.raises(CommandError, match=None) as err:
            validate(key, payload, "pkm", VERBS)
        assert isinstance(err.value, RtctrlError) and isinstance(err.value, ValueError)
        assert words in str(err.value), (payload, str(err.value))


def test_nesting_depth_counts_brackets_outside_strings_only():
    assert nesting_depth(b'{"a": [1, {"b": 2}]}') == 3
    assert nesting_depth(b'{"a": "[[[[[[[[\\"]]]]"}') == 1          # inside a string (with an escaped quote)
    assert nesting_depth(b"[" * 100000) == MAX_DEPTH + 1               # stops counting past the limit


def test_replay_guard_refuses_replays_and_stale_sequence_numbers():
    guard = ReplayGuard()
    assert guard.admit({"nonce": "n-000001"}, now=0.0) == [("nonce", "n-000001", 0.0)]
    with pytest.raises(CommandError, match="replayed"):
        guard.admit({"nonce": "n-000001"}, now=1.0)
    guard.admit({"client": "a", "seq": 5}, now=1.0)
    for seq in (5, 4):
        with pytest.raises(CommandError, match="stale: seq"):
            guard.admit({"client": "a", "seq": seq}, now=2.0)
    guard.admit({"client": "b", "seq": 1}, now=2.0)                  # per client
    guard.admit({"client": "a", "seq": 6}, now=2.0)
    # a refused command is not remembered; the state carries over to a restarted sidecar
    with pytest.raises(CommandError):
        guard.admit({"client": "a", "seq": 9, "nonce": "n-000001"}, now=3.0)
    heir = ReplayGuard(guard.entries(now=3.0))
    guard.admit({"client": "a", "seq": 9}, now=3.0)
    with pytest.raises(CommandError, match="replayed"):
        heir.admit({"nonce": "n-000001"}, now=3.0)
    with pytest.raises(CommandError, match="stale"):
        heir.admit({"client": "a", "seq": 6}, now=3.0)
    # bounded memory: nonces expire after the window, at most NONCE_MAX are kept
    g = ReplayGuard()
    g.admit({"nonce": "old-nonce"}, now=0.0)
    g.admit({"nonce": "old-nonce"}, now=NONCE_WINDOW + 1.0)          # forgotten after the window
    for i in range(NONCE_MAX + 10):
        g.admit({"nonce": f"nonce-{i:06d}"}, now=NONCE_WINDOW + 2.0)
    assert len(g.entries(now=NONCE_WINDOW + 2.0)) <= NONCE_MAX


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


ROOT = Path(__file__).resolve().parents[1]


def test_a_zenoh_files_users_dictionary_is_found_next_to_it_from_any_folder(tmp_path, monkeypatch):
    """zenoh reads ``dictionary_file`` relative to the working directory; a daemon under systemd
    (or from an installed wheel) starts elsewhere, so we resolve it against the JSON5 file."""
    from rtctrl.telemetry.session import _from_file

    monkeypatch.chdir(tmp_path)
    for name in ("zenoh-acl.json5", "zenoh-router.json5"):
        conf = _from_file(ROOT / "config" / name, "telemetry.zenoh_config")
        path = json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file"))
        assert Path(path) == ROOT / "config" / "zenoh-users.txt" and Path(path).is_file()
