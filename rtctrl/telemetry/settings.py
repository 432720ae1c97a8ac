"""The ``telemetry`` and ``foxglove`` configuration sections (light module: no zenoh or foxglove import)."""
from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass

from rtctrl.command_rules import VERBS
from rtctrl.schema import setting
from rtctrl.errors import ConfigError


_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/.+$")


@dataclass(frozen=True)
class TelemetryConfig:
    """Zenoh telemetry, liveliness, queryables and the command plane of one daemon.

    Keys are ``rtctrl/<name>/{telemetry,status,events,alive,stats,config,cmd/<verb>}``.
    Defaults keep everything on this machine: peer mode listening on loopback
    only, multicast and gossip scouting off, command plane off.
    """

    enabled: bool = setting(True, doc="run the zenoh publisher in the sidecar (the recorder runs regardless)")
    name: str = setting("pkm", doc="robot name: the <name> of every key rtctrl/<name>/...; letters, digits, "
                        "'-' and '_' only (1..64)")
    mode: str = setting("peer", doc="zenoh session mode of the daemon", choices=("peer", "client"))
    listen: tuple[str, ...] = setting(("tcp/127.0.0.1:7447",), doc="zenoh endpoints the daemon listens on "
                                      "(loopback only by default; e.g. tcp/0.0.0.0:7447 to accept other machines)")
    connect: tuple[str, ...] = setting((), doc="zenoh endpoints the daemon connects to (e.g. a router "
                                       "tcp/10.0.0.2:7447); empty = none")
    multicast_scouting: bool = setting(False, doc="zenoh multicast scouting (discovery of peers on the LAN)")
    gossip_scouting: bool = setting(False, doc="zenoh gossip scouting (peers learn of each other through peers)")
    zenoh_config: str | None = setting(None, doc="path of a zenoh JSON5 config file used instead of mode, "
                                       "listen, connect and scouting (e.g. zenoh-acl.json5, the shipped one for access "
                                       "control; relative = to this configuration file's folder); null = build it "
                                       "from those keys")
    decimation: int = setting(1, unit="cycles", doc="publish every N-th cycle record on rtctrl/<name>/telemetry "
                              "(1 = every cycle; the recorder always gets every cycle)", ge=1)
    status_period: float = setting(1.0, unit="s", doc="period of rtctrl/<name>/status", gt=0.0, le=60.0)
    ring_capacity: int = setting(8192, unit="records", doc="shared-memory ring between loop and sidecar; when "
                                 "the sidecar falls this far behind, records are dropped and counted "
                                 "(300 B per record)", ge=16, le=1048576)
    sidecar_nice: int = setting(10, doc="nice value of the sidecar process (0..19; higher = yields the CPU to "
                                "the loop sooner; it also avoids the loop's CPU when loop.realtime.cpu is set)",
                                ge=0, le=19)
    sidecar_restarts: int = setting(3, doc="times a sidecar that died (or hung) is restarted during one run, each "
                                    "time with a new recording file <stem>-2.mcap, -3 ... that continues the run; "
                                    "0 = never", ge=0, le=100)
    sidecar_grace: float = setting(2.0, unit="s", doc="with the command plane on: the loop brings the robot to "
                                   "a safe stop when the sidecar (hence the remote stop) has given no sign of life "
                                   "for this long: dead, or hung (its heartbeat unchanged); a heartbeat and a "
                                   "restarted sidecar's return are signs of life. A restart took 0.55-1.74 s here "
                                   "(1.87-2.37 s beside two CPU hogs: then it may stop the robot)",
                                   gt=0.0, le=10.0)
    commands: bool = setting(False, doc="serve the command plane rtctrl/<name>/cmd/<verb> (off by default; "
                             "restrict who may send with zenoh access control, see config/zenoh-acl.json5); "
                             "the loop then runs until a stop command or a signal, holding the trajectory's "
                             "end and surviving disable and safety stops")
    command_verbs: tuple[str, ...] = setting(VERBS, doc="verbs accepted when the command plane is on; others "
                                             "get an error reply", choices=VERBS)
    command_timeout: float = setting(1.0, unit="s", doc="a command the loop has not taken within this time "
                                     "expires: never carried out, error reply to the client", gt=0.0, le=30.0)

    def validate(self) -> None:
        if not _NAME.match(self.name):
            raise ConfigError("name", f"must be 1..64 letters, digits, '-' or '_' (it is a key chunk), "
                              f"got {self.name!r}")
        for key in ("listen", "connect"):
            for i, ep in enumerate(getattr(self, key)):
                if not _ENDPOINT.match(ep):
                    raise ConfigError(f"{key}[{i}]", f"must be a zenoh endpoint like tcp/127.0.0.1:7447, got {ep!r}")
        if self.zenoh_config is not None and not self.zenoh_config.strip():
            raise ConfigError("zenoh_config", "must be a file path or null")
        if len(set(self.command_verbs)) != len(self.command_verbs):
            raise ConfigError("command_verbs", f"lists a verb twice: {list(self.command_verbs)}")


@dataclass(frozen=True)
class FoxgloveConfig:
    """The live Foxglove WebSocket server of the sidecar: the Foxglove app connects to ws://host:port.

    Off by default. It binds loopback unless ``host`` names another address: the
    Foxglove protocol has no authentication, so whoever reaches the port sees the
    telemetry (read only: the server offers no client publishing, services or parameters).
    """

    enabled: bool = setting(False, doc="serve the live Foxglove WebSocket (ws://<host>:<port>) from the sidecar: "
                            "robot scene, cycle records, status and events, the MCAP's topics")
    host: str = setting("127.0.0.1", doc="IP address the Foxglove server binds: 127.0.0.1 or ::1 (this machine "
                        "only); another address, e.g. 0.0.0.0, serves the network (no authentication)")
    port: int = setting(8765, doc="TCP port of the Foxglove server (Foxglove's default 8765)", ge=1, le=65535)
    scene_rate: float = setting(25.0, unit="Hz", doc="rate of the robot scene /rtctrl/scene (foxglove.SceneUpdate) "
                                "and tool frame /rtctrl/tf sent live", gt=0.0, le=200.0)
    cycle_rate: float = setting(50.0, unit="Hz", doc="rate of the cycle records (/rtctrl/cycle: torques, timing, "
                                "y and r) sent live; the recording keeps every cycle", gt=0.0, le=1000.0)

    def validate(self) -> None:
        try:
            ipaddress.ip_address(self.host)
        except ValueError:
            # a name could resolve to a non-loopback address: a bind beyond this machine must be written out
            raise ConfigError("host", f"must be an IP address (127.0.0.1 or ::1 = this machine only, "
                              f"0.0.0.0 = every interface), got {self.host!r}") from None
