"""The live Foxglove WebSocket server of the sidecar (``foxglove.*``), seen by a real WebSocket client.

The daemon is a real ``rtctrl run`` subprocess on the sim backend; the client is the ``websockets``
package on loopback, speaking the Foxglove WebSocket protocol as the Foxglove app does. The scene's
protobuf payload is decoded here through the schema the server advertises (a ``FileDescriptorSet``,
read with the protobuf wire format below), so that the test reads what any client would read.
"""
from __future__ import annotations

import base64
import json
import math
import os
import queue
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from rtctrl import config
from rtctrl.errors import ConfigError, TelemetryError

from telemetry_fixtures import ROOT, free_port, shm_segments, sidecar_of, wait_for
from timing_fixtures import LIFTED_TIMING

#: the SDK's server speaks ``foxglove.sdk.v1`` (the ``foxglove.websocket.v1`` protocol under a new name;
#: it refuses a client offering only the old name with HTTP 400): offer both, as the Foxglove app does
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
TIMEOUT = 120.0     # s, generous: a shared 2-core VM


# ---------------------------------------------------------------------------- protobuf wire format
def _varint(buf: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        shift += 7
        if not b & 0x80:
            return value, i


def _fields(buf: bytes) -> list[tuple[int, int, Any]]:
    """(field number, wire type, raw value) of every field of one protobuf message."""
    out, i = [], 0
    while i < len(buf):
        key, i = _varint(buf, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(buf, i)
        elif wire == 1:
            value, i = buf[i:i + 8], i + 8
        elif wire == 2:
            size, i = _varint(buf, i)
            value, i = buf[i:i + size], i + size
        elif wire == 5:
            value, i = buf[i:i + 4], i + 4
        else:
            raise AssertionError(f"unexpected wire type {wire}")
        out.append((number, wire, value))
    return out


def _descriptors(fds: bytes) -> dict[str, dict[int, tuple[str, int, str]]]:
    """Message full name -> {field number: (name, type, type name)} of a FileDescriptorSet (the numbers
    are those of google/protobuf/descriptor.proto)."""
    out: dict[str, dict[int, tuple[str, int, str]]] = {}
    for n, _, file in _fields(fds):
        assert n == 1                                    # FileDescriptorSet.file
        parts = _fields(file)
        package = next((v.decode() for k, _, v in parts if k == 2), "")
        for k, _, msg in parts:
            if k != 4:                                   # FileDescriptorProto.message_type
                continue
            mparts = _fields(msg)
            name = next(v.decode() for kk, _, v in mparts if kk == 1)
            table = out.setdefault(f"{package}.{name}", {})
            for kk, _, fld in mparts:
                if kk == 2:                              # DescriptorProto.field
                    f = {a: v for a, _, v in _fields(fld)}
                    table[f[3]] = (f[1].decode(), f[5], f.get(6, b"").decode().lstrip("."))
    return out


def _decode(buf: bytes, message: str, types: dict[str, dict[int, tuple[str, int, str]]]) -> dict[str, Any]:
    """A protobuf message as a dict (every field a list of values), nested messages decoded too."""
    out: dict[str, list[Any]] = {}
    for number, wire, raw in _fields(buf):
        name, ftype, type_name = types[message][number]
        if ftype == 11:                                  # TYPE_MESSAGE
            value: Any = _decode(raw, type_name, types)
        elif ftype == 9:                                 # TYPE_STRING
            value = raw.decode()
        elif ftype == 1 and wire == 1:                   # TYPE_DOUBLE
            value = struct.unpack("<d", raw)[0]
        else:
            value = raw
        out.setdefault(name, []).append(value)
    return out


def _xy(point: dict[str, Any]) -> tuple[float, float]:
    """x, y of a decoded Point3 / Vector3 (proto3 leaves zeros out)."""
    return point.get("x", [0.0])[0], point.get("y", [0.0])[0]


# ---------------------------------------------------------------------------- the client
def _open(ws: Any, topics: dict[str, int]) -> dict[str, dict]:
    """Read serverInfo and the advertisements until every topic of ``topics`` (topic -> subscription id)
    is advertised, subscribe to them; the advertised channels by topic."""
    assert ws.subprotocol == "foxglove.sdk.v1"
    info = json.loads(ws.recv(timeout=TIMEOUT))
    assert info["op"] == "serverInfo" and info["capabilities"] == []
    channels: dict[str, dict] = {}
    while not set(topics) <= set(channels):
        adv = json.loads(ws.recv(timeout=TIMEOUT))
        assert adv["op"] == "advertise"
        channels.update({c["topic"]: c for c in adv["channels"]})
    ws.send(json.dumps({"op": "subscribe", "subscriptions": [
        {"id": sub, "channelId": channels[topic]["id"]} for topic, sub in topics.items()]}))
    return channels | {"": info}


def _receive(ws: Any, want: dict[int, int]) -> dict[int, list[tuple[int, bytes]]]:
    """Binary Message Data until ``want`` (subscription id -> count) is met: id -> [(log_time, payload)]."""
    got: dict[int, list[tuple[int, bytes]]] = {sub: [] for sub in want}
    end = time.monotonic() + TIMEOUT
    while any(len(got[sub]) < n for sub, n in want.items()):
        assert time.monotonic() < end, f"messages per subscription: { {s: len(v) for s, v in got.items()} }"
        msg = ws.recv(timeout=TIMEOUT)
        if isinstance(msg, bytes):
            assert msg[0] == 0x01                        # opcode Message Data
            sub = int.from_bytes(msg[1:5], "little")
            got.setdefault(sub, []).append((int.from_bytes(msg[5:13], "little"), msg[13:]))
    return got


def _scene(channel: dict, payload: bytes) -> dict[str, dict]:
    """entity id -> decoded SceneEntity of one /rtctrl/scene payload, read through the advertised schema."""
    update = _decode(payload, "foxglove.SceneUpdate", _descriptors(base64.b64decode(channel["schema"])))
    return {e["id"][0]: e for e in update["entities"]}


# ---------------------------------------------------------------------------- the daemon
class _Daemon:
    """``rtctrl run`` in a subprocess; its stderr lines go to a queue (read by a thread)."""

    def __init__(self, tmp: Path, *sets: str, duration: float = 60.0) -> None:
        cmd = [sys.executable, "-m", "rtctrl", "run", "--duration", f"{duration:g}", "--record",
               str(tmp / "run.mcap"), "--summary-json", str(tmp / "summary.json")]
        base = ("controller.kind=computed_torque", *LIFTED_TIMING, f"telemetry.listen=[tcp/127.0.0.1:{free_port()}]")
        for s in (*base, *sets):
            cmd += ["--set", s]
        env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     text=True)
        self.lines: queue.Queue[str] = queue.Queue()
        self.err: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.err.append(line)
            self.lines.put(line)

    def wait_line(self, text: str, timeout: float = TIMEOUT) -> str:
        end = time.monotonic() + timeout
        while True:
            try:
                line = self.lines.get(timeout=max(0.0, end - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"no stderr line with {text!r}; stderr: {''.join(self.err)[-2000:]}") from None
            if text in line:
                return line

    def stop(self, timeout: float = TIMEOUT) -> int:
        """SIGINT (the clean stop), then its exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        return self.proc.wait(timeout)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


def test_a_websocket_client_sees_the_robot_move(tmp_path):
    """serverInfo and advertise name the scene channel; after the subscription, binary scene messages
    arrive whose entities are the four arms and the platform, in the robot's geometry: each arm runs from
    its drive A_i over its elbow (|B_i - A_i| = l1) to the platform (|P - B_i| = l2, which holds only when
    the scene's tool point and the encoder angles theta belong together: the model's FK); cycle records
    follow at the decimated rate, and the run ends cleanly with a complete recording."""
    port = free_port()
    robot = config.default().robot
    daemon = _Daemon(tmp_path, "foxglove.enabled=true", f"foxglove.port={port}", "telemetry.name=fox1")
    try:
        line = daemon.wait_line("Foxglove live view on")
        assert f"ws://127.0.0.1:{port}" in line
        try:
            with connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=TIMEOUT) as ws:
                channels = _open(ws, {"/rtctrl/scene": 7, "/rtctrl/cycle": 8})
                got = _receive(ws, {7: 3, 8: 3})
        except ConnectionClosed as exc:          # the server went away: the daemon's end says why
            code = daemon.proc.wait(TIMEOUT)
            raise AssertionError(f"{exc}; daemon exit {code}, stderr: {''.join(daemon.err)[-3000:]}") from None
        received_ns = time.time_ns()
        code = daemon.stop()
        assert code in (0, 4), "".join(daemon.err)[-3000:]
    finally:
        daemon.kill()
    assert channels[""]["name"] == "rtctrl fox1"
    scene = channels["/rtctrl/scene"]
    assert scene["schemaName"] == "foxglove.SceneUpdate" and scene["encoding"] == "protobuf"
    assert channels["/rtctrl/cycle"]["schemaName"] == "rtctrl.Cycle"
    log_time, payload = got[7][-1]
    assert 0 < received_ns - log_time < 600e9         # Unix time, as in the recording
    entities = _scene(scene, payload)
    assert {"arms", "platform"} <= set(entities)
    assert all(e["frame_id"] == ["world"] for e in entities.values())
    (platform,) = entities["platform"]["cylinders"]
    p = _xy(platform["pose"][0]["position"][0])
    assert max(map(abs, p)) <= robot.workspace_half
    a = robot.a
    arms = entities["arms"]["lines"]
    assert len(arms) == 4
    for arm, drive in zip(arms, [(a, a), (-a, a), (-a, -a), (a, -a)]):
        pa, pb, pp = (_xy(q) for q in arm["points"])
        assert pa == pytest.approx(drive, abs=1e-12)
        assert math.dist(pa, pb) == pytest.approx(robot.l1, abs=1e-9)
        assert math.dist(pb, pp) == pytest.approx(robot.l2, abs=1e-6)
        assert pp == pytest.approx(p, abs=1e-12)
    cycles = [json.loads(data) for _, data in got[8]]
    t = [c["t_deadline"] for c in cycles]
    assert all(b - a >= 1 / 50 - 1e-9 for a, b in zip(t, t[1:]))        # foxglove.cycle_rate 50 Hz
    assert [c["cycle"] for c in cycles] == sorted(c["cycle"] for c in cycles)
    summary = json.loads((tmp_path / "summary.json").read_text())
    side = summary["sidecar"]
    assert side["failures"] == {} and not side["telemetry_lost"] and side["restarts"] == 0
    assert side["records_lost"] == 0 and side["records_unrecorded"] == 0
    # exit 4 only for events the loop could not queue: on this shared VM the loop stalls (> 2 periods)
    # by the hundred, one "stall" event each, beyond the 256-slot event ring; nothing of the live view
    assert (code, side["ok"]) == (0, True) or (code == 4 and side["events_dropped"] > 0), side
    assert side["foxglove_sent"]["scene"] >= 3 and side["foxglove_sent"]["cycle"] >= 3
    from rtctrl.recording import read_recording

    assert len(read_recording(tmp_path / "run.mcap").cycles) == summary["cycles"]


def test_a_taken_port_fails_the_start_naming_the_key_and_leaves_no_recording(tmp_path):
    """The Foxglove port held by a real socket: the start fails with one line naming foxglove.port, before
    any recording file exists (the zenoh session is closed again, no shared memory is left)."""
    before = shm_segments()
    held = socket.socket()
    held.bind(("127.0.0.1", 0))
    held.listen()
    port = held.getsockname()[1]
    try:
        cfg = config.load(None, ["foxglove.enabled=true", f"foxglove.port={port}",
                                 f"telemetry.listen=[tcp/127.0.0.1:{free_port()}]"])
        record = tmp_path / "port.mcap"
        side = sidecar_of(cfg, record, {}, foxglove=cfg.foxglove)
        with pytest.raises(TelemetryError, match=rf"^foxglove.port: 127.0.0.1:{port} is already in use .*"
                                                 r"Address already in use") as err:
            side.start()
        assert "\n" not in str(err.value)
        assert not side.alive and side.stop()["sidecar"] == "failed"
    finally:
        held.close()
    assert list(tmp_path.iterdir()) == []
    assert shm_segments() <= before


def test_the_port_is_free_again_after_the_sidecar_stops(tmp_path):
    """A sidecar serving Foxglove (zenoh off, no recording) starts, stops cleanly and releases the port."""
    port = free_port()
    cfg = config.load(None, ["foxglove.enabled=true", f"foxglove.port={port}", "telemetry.enabled=false"])
    side = sidecar_of(cfg, None, {}, foxglove=cfg.foxglove)
    side.start()
    try:
        with connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=TIMEOUT) as ws:
            assert json.loads(ws.recv(timeout=TIMEOUT))["op"] == "serverInfo"
    finally:
        out = side.stop()
    assert out["sidecar"] == "ok" and out["failures"] == {} and out["ok"]
    with socket.socket() as s:            # a listener may take the port again (the closed connection's
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)     # TIME_WAIT aside, as for any server)
        s.bind(("127.0.0.1", port))                       # "Address already in use" while one listens
        s.listen()


def test_a_restarted_sidecar_serves_the_live_view_again(tmp_path):
    """SIGKILL of the sidecar: its client's connection ends, the restarted sidecar listens on the same port
    and a new client gets scenes again; the Foxglove part never failed."""
    from rtctrl.model.kinematics import Kinematics
    from rtctrl.model.trajectory import Reference
    from rtctrl.record import new_records
    from rtctrl.telemetry.scene import SceneGeometry

    port = free_port()
    cfg = config.load(None, ["foxglove.enabled=true", f"foxglove.port={port}", "telemetry.enabled=false"])
    kin = Kinematics(cfg.robot)
    geometry = SceneGeometry(kin, Reference(cfg.trajectory).path_points(), cfg.robot.workspace_half)
    side = sidecar_of(cfg, None, {}, foxglove=cfg.foxglove, scene=geometry)
    side.start()
    halt = threading.Event()

    def produce() -> None:            # a 500 Hz loop: the tool on a 2 cm circle, angles by the model's IK
        rec = new_records(1)[0]
        k = 0
        while not halt.is_set():
            p = 0.02 * np.array([math.cos(k * 0.002), math.sin(k * 0.002)])
            rec["cycle"], rec["t_deadline"], rec["y"], rec["r"], rec["theta"] = k, time.monotonic(), p, p, kin.ik(p)
            side.sink.push(rec)
            k += 1
            halt.wait(0.002)

    producer = threading.Thread(target=produce, daemon=True)
    producer.start()
    try:
        url = f"ws://127.0.0.1:{port}"
        with connect(url, subprotocols=SUBPROTOCOLS, open_timeout=TIMEOUT) as ws:
            scene = _open(ws, {"/rtctrl/scene": 1})["/rtctrl/scene"]
            assert "arms" in _scene(scene, _receive(ws, {1: 1})[1][0][1])
            first = side.pid
            assert first is not None
            os.kill(first, signal.SIGKILL)
            with pytest.raises(ConnectionClosed):
                while True:
                    ws.recv(timeout=TIMEOUT)
        wait_for(lambda: side.restarts == 1 and not side.lost, TIMEOUT, "the restarted sidecar")
        assert side.pid != first
        with connect(url, subprotocols=SUBPROTOCOLS, open_timeout=TIMEOUT) as ws:
            scene = _open(ws, {"/rtctrl/scene": 1})["/rtctrl/scene"]
            assert "arms" in _scene(scene, _receive(ws, {1: 1})[1][0][1])
    finally:
        halt.set()
        producer.join(10)
        out = side.stop()
    assert out["restarts"] == 1 and out["sidecar"] == "ok" and "foxglove" not in out["failures"]


@pytest.mark.parametrize("override, key", [
    ("foxglove.host=localhost", "foxglove.host"),          # a name may resolve beyond loopback: an IP only
    ("foxglove.host=''", "foxglove.host"),
    ("foxglove.port=0", "foxglove.port"),
    ("foxglove.port=65536", "foxglove.port"),
    ("foxglove.scene_rate=0", "foxglove.scene_rate"),
    ("foxglove.cycle_rate=-1", "foxglove.cycle_rate"),
])
def test_bad_values_name_their_key(override, key):
    with pytest.raises(ConfigError) as err:
        config.load(None, [override])
    assert err.value.key == key


def test_defaults_are_off_and_local():
    f = config.default().foxglove
    assert not f.enabled and f.host == "127.0.0.1" and f.port == 8765
    assert config.load(None, ["foxglove.host=0.0.0.0"]).foxglove.host == "0.0.0.0"   # written out: allowed
    assert config.load(None, ["foxglove.host='::1'"]).foxglove.host == "::1"
