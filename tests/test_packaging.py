"""The package an integrator installs: the built wheel (not the checkout, not editable) in a fresh
venv, used from an unrelated folder.

The wheel is built once per session from a copy of the sources (the checkout's build/ is never
touched); the venv has ``--system-site-packages`` so the dependencies come from the system site,
and the wheel is installed with ``--no-deps``. Every command runs from a temporary working
directory with no PYTHONPATH, and the venv's ``rtctrl`` is checked to be the wheel's.

Also here: the shipped configurations in the checkout (`--config NAME`, `rtctrl config`).
"""
from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import shutil
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest

from rtctrl import __version__, config
from rtctrl.errors import ConfigError
from telemetry_fixtures import free_port
from timing_fixtures import LIFTED_TIMING

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ("rtctrl", "drivers", "sim_hw", "config", "pyproject.toml", "README.md", "LICENSE")
SHIPPED = ("default", "hil-udp", "hil-virtual", "socketcan")


def _can_build_offline() -> bool:
    """setuptools builds a wheel without build isolation when it has bdist_wheel: its own (>= 70.1)
    or the ``wheel`` package's."""
    version = tuple(int(x) for x in importlib.metadata.version("setuptools").split(".")[:2])
    return version >= (70, 1) or importlib.util.find_spec("wheel") is not None


@pytest.fixture(scope="session")
def installed(tmp_path_factory):
    """(venv bin folder, the wheel, an environment without PYTHONPATH, seconds it took)."""
    t0 = time.monotonic()
    base = tmp_path_factory.mktemp("wheel")
    src = base / "src"
    src.mkdir()
    for name in SOURCES:
        path = ROOT / name
        if path.is_dir():
            shutil.copytree(path, src / name, symlinks=True,
                            ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info"))
        else:
            shutil.copy2(path, src / name)
    dist = base / "dist"
    build = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(src)]
    if _can_build_offline():
        build.insert(4, "--no-build-isolation")
    proc = subprocess.run(build, cwd=base, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (wheel,) = dist.glob("rtctrl-*.whl")
    venv = base / "venv"
    # no pip in the venv (ensurepip alone takes half a minute here): this pip installs into it
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", "--without-pip", str(venv)], check=True,
                   timeout=120)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["PATH"] = f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    proc = subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "-q",
                           "--no-deps", "--no-index", "--force-reinstall", str(wheel)], cwd=base, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return venv / "bin", wheel, env, time.monotonic() - t0


def _rtctrl(installed, cwd: Path, *args: str, timeout: float = 180) -> subprocess.CompletedProcess:
    bin_dir, _, env, _ = installed
    return subprocess.run([str(bin_dir / "rtctrl"), *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)


# --------------------------------------------------------------------------- the wheel
def test_the_wheel_carries_the_configs_the_license_and_the_metadata(installed):
    _, wheel, _, took = installed
    print(f"wheel built and installed in a fresh venv in {took:.1f} s")
    names = zipfile.ZipFile(wheel).namelist()
    shipped = {p.name for p in (ROOT / "config").iterdir() if p.suffix in (".yaml", ".json5")} | {"zenoh-users.txt"}
    assert {f"rtctrl/configs/{n}" for n in shipped} <= set(names)
    assert not any(n.startswith("config/") for n in names)          # no top-level 'config' package
    assert any(n.endswith(".dist-info/licenses/LICENSE") or n.endswith(".dist-info/LICENSE") for n in names)
    meta = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert f"Version: {__version__}" in meta and "License :: OSI Approved :: MIT License" in meta
    for pkg in ("rtctrl/py.typed", "drivers/py.typed", "sim_hw/py.typed"):
        assert pkg in names
    for eds in (ROOT / "drivers" / "canopen402").glob("*.eds"):      # the drives' EDS, when one ships
        assert f"drivers/canopen402/{eds.name}" in names


def test_version_and_the_wheel_not_the_checkout(installed, tmp_path):
    bin_dir = installed[0]
    proc = _rtctrl(installed, tmp_path, "--version")
    assert proc.returncode == 0 and proc.stdout.strip() == f"rtctrl {__version__}", proc.stderr
    where = subprocess.run([str(bin_dir / "python"), "-c", "import rtctrl, rtctrl.config as c; "
                            "print(rtctrl.__file__); print(c.SHIPPED)"], cwd=tmp_path, env=installed[2],
                           capture_output=True, text=True, timeout=60)
    module, shipped = where.stdout.split()
    venv = bin_dir.parent.resolve()
    assert Path(module).resolve().is_relative_to(venv), module
    assert Path(shipped).resolve().is_relative_to(venv) and (Path(shipped) / "default.yaml").is_file()


def test_show_default_then_run_it_from_an_unrelated_folder(installed, tmp_path):
    proc = _rtctrl(installed, tmp_path, "config", "show", "default")
    assert proc.returncode == 0, proc.stderr
    (tmp_path / "mine.yaml").write_text(proc.stdout)
    assert proc.stdout == (ROOT / "config" / "default.yaml").read_text()
    port = free_port()              # 7447 may be held by a parallel test run
    run = _rtctrl(installed, tmp_path, "run", "--config", "mine.yaml", "--duration", "3",
                  "--set", f"telemetry.listen=[tcp/127.0.0.1:{port}]", *[f"--set={s}" for s in LIFTED_TIMING])
    assert run.returncode == 0, run.stderr
    assert "rtctrl run: completed after" in run.stdout and "tracking RMS" in run.stdout


def test_run_a_shipped_config_by_name(installed, tmp_path):
    run = _rtctrl(installed, tmp_path, "run", "--config", "hil-virtual", "--duration", "2",
                  "--set", "telemetry.enabled=false", "--set", "recording.enabled=false",
                  *[f"--set={s}" for s in LIFTED_TIMING])
    assert run.returncode == 0, run.stderr
    assert "drives configured (canopen402)" in run.stdout and "rtctrl run: completed after" in run.stdout


def test_init_copies_for_editing_and_refuses_to_overwrite(installed, tmp_path):
    dest = tmp_path / "etc-rtctrl"
    first = _rtctrl(installed, tmp_path, "config", "init", str(dest))
    assert first.returncode == 0, first.stderr
    copied = sorted(p.name for p in dest.iterdir())
    assert {"default.yaml", "hil-virtual.yaml", "zenoh-acl.json5", "zenoh-users.txt"} <= set(copied)
    (dest / "default.yaml").write_text("# edited\n")
    again = _rtctrl(installed, tmp_path, "config", "init", str(dest))
    assert again.returncode == 1 and f"{dest / copied[0]} exists: not overwritten" in again.stderr   # the first
    assert (dest / "default.yaml").read_text() == "# edited\n"                 # nothing was copied
    # a configuration beside the copies names a zenoh file by its bare name: it resolves beside it
    (dest / "robot.yaml").write_text("telemetry:\n  zenoh_config: zenoh-acl.json5\n")
    bin_dir, _, env, _ = installed
    where = subprocess.run([str(bin_dir / "python"), "-c", "import sys, rtctrl.config as c; "
                            "print(c.load(sys.argv[1]).telemetry.zenoh_config)", str(dest / "robot.yaml")],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert where.returncode == 0 and Path(where.stdout.strip()) == dest / "zenoh-acl.json5", where.stderr
    assert Path(where.stdout.strip()).is_file()
    forced = _rtctrl(installed, tmp_path, "config", "init", str(dest), "--force")
    assert forced.returncode == 0
    assert (dest / "default.yaml").read_text() == (ROOT / "config" / "default.yaml").read_text()


# --------------------------------------------------------------------------- names and relative paths
def test_a_name_loads_the_shipped_config_and_a_path_stays_a_path(tmp_path, monkeypatch):
    assert config.shipped_names() == sorted(SHIPPED)
    assert config.load("hil-virtual").drives.backend == "canopen402"
    assert config.load("hil-virtual") == config.load(ROOT / "config" / "hil-virtual.yaml")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match=r"^no config file nope and no shipped config of that name "
                                          r"\(shipped: default, hil-udp, hil-virtual, socketcan\)$"):
        config.load("nope")
    with pytest.raises(ConfigError, match="cannot read config file default.yaml"):
        config.load("default.yaml")              # a suffix: a path (relative to the working directory)
    (tmp_path / "default").write_text("loop: {period: 0.004}\n")
    assert config.load("default").loop.period == 0.004   # an existing file wins over the shipped name


def test_a_config_files_relative_zenoh_file_is_beside_it(tmp_path, monkeypatch):
    folder = tmp_path / "etc"
    folder.mkdir()
    (folder / "robot.yaml").write_text("telemetry:\n  zenoh_config: zenoh-acl.json5\n")
    monkeypatch.chdir(tmp_path)
    assert config.load(folder / "robot.yaml").telemetry.zenoh_config == str(folder / "zenoh-acl.json5")
    # an override is relative to the working directory, an absolute path stays
    cfg = config.load(folder / "robot.yaml", ["telemetry.zenoh_config=here.json5"])
    assert cfg.telemetry.zenoh_config == "here.json5"
    (folder / "abs.yaml").write_text("telemetry:\n  zenoh_config: /srv/z.json5\n")
    assert config.load(folder / "abs.yaml").telemetry.zenoh_config == "/srv/z.json5"


def test_config_show_default_equals_the_builtin_defaults_from_the_cli(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-m", "rtctrl", "config", "show", "default"], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    (tmp_path / "mine.yaml").write_text(proc.stdout)
    assert config.load(tmp_path / "mine.yaml") == config.default()
    bad = subprocess.run([sys.executable, "-m", "rtctrl", "config", "show", "../pyproject.toml"], cwd=tmp_path,
                         env=env, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 1 and "no shipped configuration or file named '../pyproject.toml'" in bad.stderr


def test_config_list_names_every_shipped_file(capsys):
    from rtctrl.cli import main

    assert main(["config", "list"]) == 0
    out = capsys.readouterr().out
    listed = [line.split()[0] for line in out.splitlines()[1:]]
    assert listed[:len(SHIPPED)] == sorted(SHIPPED)                  # the names --config takes, first
    assert set(listed[len(SHIPPED):]) == {p.name for p in (ROOT / "config").iterdir() if p.suffix != ".yaml"}
    assert "hil-virtual                 hardware-in-the-loop on a virtual CAN bus, in one process." in out
