"""Configuration: defaults, the documented YAML, overrides, and bad input."""
from __future__ import annotations

import dataclasses
import os
import random
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from rtctrl import config
from rtctrl.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
DEFAULT_YAML = REPO / "config" / "default.yaml"


def _leaves(data: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in data.items():
        path = f"{prefix}.{key}" if prefix else key
        if isinstance(value, dict):
            out.update(_leaves(value, path))
        else:
            out[path] = value
    return out


def test_default_yaml_equals_builtin_defaults():
    """config/default.yaml lists every key, with exactly the built-in default values."""
    from_file = config.load(DEFAULT_YAML)
    assert from_file == config.default()
    listed = set(_leaves(yaml.safe_load(DEFAULT_YAML.read_text())))
    schema = {path for path, *_ in config.describe_fields()}
    assert schema - listed == set(), "keys missing from config/default.yaml"


def test_every_key_has_a_unit_comment_and_doc():
    """Every leaf key is documented: a doc string in the schema and a comment in the YAML."""
    lines = DEFAULT_YAML.read_text().splitlines()
    for path, _default, _unit, doc in config.describe_fields():
        assert doc, f"{path} has no doc"
        leaf = path.rsplit(".", 1)[-1]
        hits = [i for i, ln in enumerate(lines) if ln.strip().startswith(f"{leaf}:")]
        assert hits, f"{path} not in default.yaml"
        assert any("#" in lines[i] or (i > 0 and lines[i - 1].strip().startswith("#")) for i in hits), (
            f"{path} has no comment in default.yaml")


def test_shipped_configs_load():
    for path in sorted((REPO / "config").glob("*.yaml")):
        config.load(path)


def test_override_changes_only_that_key():
    cfg = config.load(DEFAULT_YAML, ["loop.period=0.001", "robot.l1=0.26"])
    base = config.default()
    assert cfg.loop.period == 0.001 and cfg.robot.l1 == 0.26
    assert dataclasses.replace(cfg, loop=base.loop, robot=base.robot) == base


def test_digest_depends_on_content():
    a = config.default()
    b = config.load(None, ["robot.m_p=0.6"])
    assert a.digest("robot") != b.digest("robot")
    assert a.digest("loop") == b.digest("loop")
    assert a.digest() == config.default().digest()


# (overrides, key the message must name, a word the reason must contain)
BAD = [
    (["robot.l1=-0.25"], "robot.l1", "> 0"),
    (["robot.m_p=0"], "robot.m_p", "> 0"),
    (["robot.m1=-1"], "robot.m1", ">= 0"),
    (["robot.a=abc"], "robot.a", "number"),
    (["robot.lenght=0.3"], "robot.lenght", "unknown key"),
    (["robot.elbow=[1, 1, 1]"], "robot.elbow", "4 elements"),
    (["robot.workspace_half=0.3"], "robot.workspace_half", "a ="),
    (["loop.period=0"], "loop.period", "> 0"),
    (["loop.period=-0.002"], "loop.period", "> 0"),
    (["loop.overrun=sometimes"], "loop.overrun", "one of"),
    (["loop.stale_limit=1.5"], "loop.stale_limit", "integer"),
    (["loop.max_command_age=0.001"], "loop.max_command_age", "2 periods"),
    (["controller.kind=pid"], "controller.kind", "one of"),
    (["controller.horizon=0"], "controller.horizon", "horizon"),
    (["trajectory.amp_x=0.2"], "trajectory", "workspace"),
    (["trajectory.kind=circle"], "trajectory.kind", "one of"),
    (["disturbance.sigma_a=-1"], "disturbance.sigma_a", ">= 0"),
    (["disturbance.alpha=1.0"], "disturbance.alpha", "< 1"),
    (["drives.backend=ethercat"], "drives.backend", "one of"),
    (["telemetry.decimation=0"], "telemetry.decimation", ">= 1"),
    (["recording.compression=gzip"], "recording.compression", "one of"),
    (["nonsense.key=1"], "nonsense", "unknown key"),
    (["plant.mass_factor=true"], "plant.mass_factor", "number"),
    (["drives.backend=canopen402", "loop.period=0.001"], "loop.period", "of the bus"),
    (["drives.backend=canopen402", "drives.bitrate=125000"], "loop.period", "drives.bitrate"),
    # found by an independent test (18 Dec): each of these was a traceback or a late exit-1 failure
    (["loop.period=1" + "0" * 400], "loop.period", "finite number"),             # OverflowError
    (["drives.node_ids=[1, 2, 3, 1" + "0" * 30 + "]"], "drives.node_ids[3]", "below 2^63"),
    (["trajectory.duration=1e-170"], "trajectory.duration", ">= 0.001"),        # ZeroDivisionError
    (["robot.sin_beta_min=0.9999"], "robot", "singular"),                       # a ModelError, exit 1
    (["design.a=1e6"], "design.a", "<= 100"),                                  # OverflowError in the LMIs
    (["design.w_u=1e308"], "design.w_u", "<= 1e+09"),                           # OverflowError in the LQR
    (["disturbance.sigma_w=[1e308, 1, 1, 1]"], "disturbance.sigma_w", "<= 1e+06"),
    (["disturbance.sigma_w=[1e-200, 1, 1, 1]"], "disturbance.sigma_w", "factor 1e6"),
    (["drives.counts_per_rev=1000000000000"], "drives.counts_per_rev", "<= 4.29497e+09"),
    (["drives.rated_torque=1e12"], "drives.rated_torque", "<= 4.29497e+06"),
    (["drives.sdo_timeout=1e308"], "drives.sdo_timeout", "<= 60"),
    (["drives.boot_timeout=1e10"], "drives.boot_timeout", "<= 600"),
    (["plant.encoder_noise=1e308"], "plant.encoder_noise", "<= 0.1"),         # was: exit 1, "fk: ... inf"
    (["disturbance.sigma_a=1e308"], "disturbance.sigma_a", "<= 100"),          # was: exit 1, "the DARE has no ..."
    (["drives.backend=canopen402", "drives.sync_cob_id=385"], "drives.sync_cob_id", "TPDO1 identifier of node 1"),
    (["drives.backend=canopen402", "drives.sync_cob_id=513"], "drives.sync_cob_id", "RPDO1 identifier of node 1"),
]


@pytest.mark.parametrize("overrides,key,word", BAD, ids=[b[1] + ":" + b[0][0] for b in BAD])
def test_bad_values_name_their_key(overrides, key, word):
    with pytest.raises(ConfigError) as info:
        config.load(DEFAULT_YAML, overrides)
    message = str(info.value)
    assert message.startswith(key), message
    assert word in message, message


def test_bad_yaml_files(tmp_path):
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    (tmp_path / "broken.yaml").write_text("robot: {l1: [\n")
    (tmp_path / "section.yaml").write_text("robot: 3\n")
    for name, word in (("list.yaml", "mapping"), ("broken.yaml", "invalid YAML"), ("section.yaml", "mapping")):
        with pytest.raises(ConfigError, match=word):
            config.load(tmp_path / name)
    with pytest.raises(ConfigError, match="cannot read"):
        config.load(tmp_path / "missing.yaml")
    with pytest.raises(ConfigError, match="key.path=value"):
        config.load(None, ["loop.period"])


def test_cli_prints_one_line_and_exits_nonzero():
    proc = subprocess.run(
        [sys.executable, "-m", "rtctrl", "simulate", "--config", str(DEFAULT_YAML), "--set", "robot.l1=-0.25"],
        capture_output=True, text=True, cwd=REPO, timeout=120,
    )
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "robot.l1: must be > 0, got -0.25" in lines[0]
    assert "Traceback" not in proc.stderr


def test_cli_help_on_every_subcommand():
    from rtctrl.cli import COMMANDS

    for name in COMMANDS:
        proc = subprocess.run([sys.executable, "-m", "rtctrl", name, "--help"],
                              capture_output=True, text=True, cwd=REPO, timeout=120)
        assert proc.returncode == 0, (name, proc.stderr)
        assert "--config" in proc.stdout and "--set" in proc.stdout


# Hostile or broken files: each gets one ConfigError line naming the file or key, never a
# traceback or a hang (the reproducers of issue 11's config probes).
def test_hostile_files_are_refused_with_one_line(tmp_path):
    cases = {
        "latin1.yaml": ("robot:\n  l1: 0.25 # caf\xe9\n".encode("latin-1"), "not UTF-8"),
        "deep.yaml": (("[" * 5000 + "]" * 5000).encode(), "nested deeper"),
        "laughs.yaml": (b"a: &a [1, 1, 1, 1, 1, 1, 1, 1, 1]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a]\n"
                        b"c: [*b, *b, *b, *b, *b, *b, *b, *b]\n", "aliases"),
        "dupkey.yaml": (b"robot:\n  l1: 0.25\n  l1: 0.3\n", "duplicate key 'l1'"),
        "dupsection.yaml": (b"loop:\n  period: 0.002\nrobot: {}\nloop:\n  spin: 0.0001\n", "duplicate key 'loop'"),
        "bigint.yaml": (b"loop:\n  stale_limit: " + b"9" * 5000 + b"\n", "invalid YAML"),
        "huge.yaml": (b"# " + b"x" * (config.MAX_FILE_BYTES + 10) + b"\n", "bytes, more than"),
        # found by an independent test (18 Dec): a TypeError and a ValueError traceback before
        "listkey.yaml": (b"? [a, b]\n: 1\n", "a key must be a name"),
        "dictkey.yaml": (b"robot:\n  ? {x: 1}\n  : 1\n", "a key must be a name"),
        "nul.yaml": (b'recording:\n  folder: "/tmp/a\\0b"\n', "recording.folder: must not contain a NUL"),
    }
    for name, (data, word) in cases.items():
        path = tmp_path / name
        path.write_bytes(data)
        with pytest.raises(ConfigError, match=word):
            config.load(path)
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)                                   # opening it would block forever
    for special in (fifo, Path("/dev/zero"), tmp_path):
        with pytest.raises(ConfigError, match="not a regular file"):
            config.load(special)


def test_numbers_are_read_as_a_user_means_them():
    assert config.load(None, ["loop.period=1e-3"]).loop.period == 0.001
    assert config.load(None, ["loop.hist_bin=2E-5"]).loop.hist_bin == 2e-5
    for item, key, word in (("loop.duration=.inf", "loop.duration", "finite"),
                            ("loop.duration=1e9", "loop.duration", "<="),
                            ("loop.hist_bin=1e-15", "loop.hist_bin", "bins"),
                            ("plant.substeps=1000000000", "plant.substeps", "<="),
                            ("trajectory.t_end=1.0e+7", "trajectory.t_end", "<=")):
        with pytest.raises(ConfigError) as info:
            config.load(None, [item])
        assert str(info.value).startswith(key) and word in str(info.value), info.value


def test_a_command_line_value_is_validated_like_the_key_and_named_as_the_option():
    cfg = config.with_value(config.default(), "loop.duration", 3.0, "--duration")
    assert cfg.loop.duration == 3.0 and cfg.robot == config.default().robot
    for bad, word in ((float("inf"), "finite"), (-1.0, "> 0"), (1e9, "<=")):
        with pytest.raises(ConfigError, match=f"^--duration: .*{word}"):
            config.with_value(config.default(), "loop.duration", bad, "--duration")


def test_command_options_are_checked_before_anything_runs(tmp_path, capsys):
    """Output paths and numbers of the commands' own options are argparse's one line, exit 2, before any
    design, run or connection. Was (an independent test, 18 Dec): a --summary-json in a missing folder
    or onto a folder was a traceback after the run (a safety stop's exit 3 lost); --out below a file,
    --cache onto a file, --scheduler without a port, monitor --interval -1 were tracebacks."""
    from rtctrl.cli import main

    afile = tmp_path / "afile"
    afile.write_text("x")
    cases = [
        (["run", "--summary-json", str(tmp_path)], "--summary-json", "is a folder"),
        (["run", "--summary-json", str(tmp_path / "missing" / "s.json")], "--summary-json", "does not exist"),
        (["plot", "x.mcap", "--out", str(tmp_path / ("a" * 300) / "x.png")], "--out", "File name too long"),
        (["study", "--out", str(tmp_path / ("a" * 300) / "x")], "--out", "File name too long"),
        (["compare", "--out", str(afile / "x")], "--out", "is not a folder"),
        (["study", "--out", str(afile / "x")], "--out", "is not a folder"),
        (["study", "--out", str(tmp_path / "s"), "--cache", str(afile)], "--cache", "is not a folder"),
        (["monitor", "--interval", "-1"], "--interval", "must be > 0"),
        (["monitor", "--duration", "nan"], "--duration", "must be > 0"),
        (["monitor", "--timeout", "1e308"], "--timeout", "at most a year"),
        (["monitor", "--expect", "-1"], "--expect", ">= 1"),
    ]
    for argv, option, word in cases:
        with pytest.raises(SystemExit) as info:
            main(argv)
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert info.value.code == 2 and f"argument {option}" in err and word in err, (argv, err)
    assert main(["study", "--out", str(tmp_path / "s"), "--scheduler", "foo", "--seeds", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("rtctrl: config error: --scheduler: cannot connect") and "\n" not in err


def _mutations(rng: random.Random, text: str):
    """Random damage to a valid configuration: deleted, duplicated or swapped characters and lines."""
    lines = text.splitlines(keepends=True)
    junk = ["*", "&", "[", "{", ":", "- ", "\t", "'", '"', "!!python/object:os.system", "1e999", "-", "~", "\x00"]
    for _ in range(rng.randint(1, 4)):
        op = rng.randrange(4)
        i = rng.randrange(len(lines))
        if op == 0:
            del lines[i]
        elif op == 1:
            lines.insert(i, lines[rng.randrange(len(lines))])
        elif op == 2:
            line = lines[i]
            j = rng.randrange(len(line) + 1)
            lines[i] = line[:j] + rng.choice(junk) + line[j:]
        else:
            j = rng.randrange(len(lines))
            lines[i], lines[j] = lines[j], lines[i]
    return "".join(lines)


def test_fuzzed_configs_load_or_fail_with_one_config_error(tmp_path):
    """A seeded fuzz of the loader (bounded: 300 documents): every outcome is a Config or a ConfigError."""
    rng = random.Random(11)
    text = DEFAULT_YAML.read_text()
    path = tmp_path / "fuzz.yaml"
    outcomes = {"loaded": 0, "refused": 0}
    for _ in range(300):
        path.write_text(_mutations(rng, text), encoding="utf-8", errors="surrogateescape")
        try:
            config.load(path)
            outcomes["loaded"] += 1
        except ConfigError as exc:
            assert "\n" not in str(exc)
            outcomes["refused"] += 1
    assert outcomes["loaded"] and outcomes["refused"]            # the fuzz reached both outcomes
