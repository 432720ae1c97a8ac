"""The robot as a Foxglove 3D scene (``foxglove.SceneUpdate``), for the recording and the live server.

One function builds the scene, :func:`scene_update`, pure (no state, no I/O): the MCAP recorder
(through :class:`SceneFeed`, at ``recording.scene_rate``) and the live Foxglove server call it, so
both show the same scene on the same topic :data:`SCENE_TOPIC`. Everything lies in the plane z = 0
of the frame :data:`FRAME` (``world``, metres; the robot's x, y axes). Entities (ids stable: each
update replaces the previous one):

* ``base``: the four drive pivots A_i (discs) and the workspace square |x|, |y| <= workspace_half;
* ``arms``: per leg one line strip A_i -> B_i -> P (proximal arm, elbow B_i, distal arm to the
  platform joint P), elbow spheres;
* ``platform``: the platform disc at P and the tool point (sphere) at P;
* ``reference``: the whole reference S (the geometry's ``reference_path``) and, when given, the
  current reference point r;
* ``travelled``: the travelled tool path, when given (the last points: :class:`SceneFeed` keeps
  ``trail`` of them).

Geometry comes from the model, never from formulas copied here: the tool point is
``kinematics.fk(theta)`` (the model's forward kinematics, :meth:`rtctrl.model.kinematics.Kinematics.fk`);
the elbows are B_i = A_i + l1 e(theta_i), the definition of the drive angle theta_i
(:mod:`rtctrl.model.kinematics`), with the model's ``anchors`` and ``l1``. The telemetry layer does
not import the model: the composition root passes a :class:`SceneGeometry` holding the model's
:class:`~rtctrl.model.kinematics.Kinematics` (any object with ``anchors``, ``l1`` and ``fk`` fits the protocol
:class:`PlanarKinematics`) and the reference path (``Reference.path_points()``).

For the live server::

    feed = SceneFeed(geometry, rate_hz)          # one per consumer: it decimates and keeps the trail
    for rec in records:                          # CYCLE_DTYPE records, in order
        update = feed.offer(rec, stamp_ns)       # foxglove.messages.SceneUpdate or None (not due)
        if update is not None:
            scene_channel.log(update, log_time=stamp_ns)

or ``scene_update(geometry, rec["theta"], stamp_ns=..., reference=rec["r"], travelled=points)`` for
one self-contained scene. Not RT (allocates; ~0.7 ms per encoded update with a full trail, median on the
shared 2-core VM): sidecar or offline only.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Protocol

import foxglove.messages as fm
import numpy as np

from rtctrl.recording.foxglove_channels import timestamp
from rtctrl.recording.schemas import SCENE_TOPIC, TF_TOPIC

__all__ = ["FRAME", "TOOL_FRAME", "SCENE_TOPIC", "TF_TOPIC", "PlanarKinematics", "SceneGeometry", "SceneFeed",
           "arm_points", "leg_points", "scene_update", "tool_transform"]

#: fixed frame of every entity (the robot's base: x, y in the plane, z up)
FRAME = "world"
#: child frame of :func:`tool_transform` (follows the tool point)
TOOL_FRAME = "tool"
#: most points of the reference S drawn (the path is subsampled evenly to at most this many)
REFERENCE_POINTS = 256
#: default number of travelled points a :class:`SceneFeed` keeps (10 s at 25 Hz)
TRAIL_POINTS = 250

_Z = 0.0
_THICK_ARM = 0.008        # m, line widths and sizes in world units (the robot is ~1 m across)
_THICK_PATH = 0.002
_PIVOT = (0.04, 0.04, 0.01)
_ELBOW = 0.018
_PLATFORM = (0.05, 0.05, 0.008)
_TOOL = 0.014
_REF_POINT = 0.012
_COLORS = {
    "base": (0.45, 0.45, 0.5, 1.0), "workspace": (0.6, 0.6, 0.6, 0.6), "proximal": (0.12, 0.47, 0.71, 1.0),
    "elbow": (0.1, 0.3, 0.5, 1.0), "platform": (0.3, 0.3, 0.3, 0.9), "tool": (0.85, 0.1, 0.1, 1.0),
    "reference": (0.17, 0.63, 0.17, 0.9), "travelled": (0.8, 0.2, 0.7, 1.0),
}


class PlanarKinematics(Protocol):
    """What the scene needs of the model (:class:`rtctrl.model.Kinematics` has it)."""

    anchors: np.ndarray            # (4, 2) m, drive pivots A_i
    l1: float                      # m, proximal arm length

    def fk(self, theta: np.ndarray) -> np.ndarray:
        """Tool position p (2,) m of the drive angles theta (4,) rad."""
        ...


@dataclass(frozen=True)
class SceneGeometry:
    """The constant part of the scene: the model's kinematics, the reference S (n, 2) m (subsampled to
    at most :data:`REFERENCE_POINTS` on construction), the workspace half side (m; None = not drawn).
    Picklable when the kinematics is (the model's is): it travels to the sidecar process."""

    kinematics: PlanarKinematics
    reference_path: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    workspace_half: float | None = None

    def __post_init__(self) -> None:
        path = np.asarray(self.reference_path, dtype=float).reshape(-1, 2)
        if len(path) > REFERENCE_POINTS:
            path = path[np.linspace(0, len(path) - 1, REFERENCE_POINTS).round().astype(int)]
        object.__setattr__(self, "reference_path", path)

    @cached_property
    def _static(self) -> tuple[list[fm.LinePrimitive], list[fm.CylinderPrimitive], list[fm.LinePrimitive]]:
        """(workspace lines, pivot discs, reference line): the primitives that never change, built once per
        process (the SDK's objects are immutable, so every update can hold the same ones)."""
        w = self.workspace_half
        square = [] if w is None else [_line(fm.LinePrimitiveLineType.LineLoop, [(w, w), (-w, w), (-w, -w), (w, -w)],
                                             "workspace", _THICK_PATH)]
        anchors = np.asarray(self.kinematics.anchors, dtype=float).reshape(4, 2)
        pivots = [fm.CylinderPrimitive(pose=_pose(ax, ay), size=fm.Vector3(x=_PIVOT[0], y=_PIVOT[1], z=_PIVOT[2]),
                                       bottom_scale=1.0, top_scale=1.0, color=_color("base")) for ax, ay in anchors]
        path = [_line(fm.LinePrimitiveLineType.LineStrip, self.reference_path, "reference", _THICK_PATH)] \
            if len(self.reference_path) > 1 else []
        return square, pivots, path

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k != "_static"}   # SDK objects do not pickle

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)


def leg_points(kinematics: PlanarKinematics, theta: Any) -> tuple[np.ndarray, np.ndarray]:
    """(anchors A (4, 2), elbows B (4, 2)) m of the drive angles theta (4,) rad: B_i = A_i + l1 e(theta_i)."""
    th = np.asarray(theta, dtype=float).reshape(4)
    anchors = np.asarray(kinematics.anchors, dtype=float).reshape(4, 2)
    return anchors, anchors + float(kinematics.l1) * np.stack([np.cos(th), np.sin(th)], axis=1)


def arm_points(kinematics: PlanarKinematics, theta: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(anchors A (4, 2), elbows B (4, 2), tool P (2,)) m of the drive angles theta (4,) rad:
    :func:`leg_points` and P = ``kinematics.fk(theta)``. Raises what ``fk`` raises
    (:class:`~rtctrl.errors.SingularPoseError` for elbows on one line)."""
    anchors, elbows = leg_points(kinematics, theta)
    tool = np.asarray(kinematics.fk(np.asarray(theta, dtype=float).reshape(4)), dtype=float).reshape(2)
    return anchors, elbows, tool


def _color(name: str) -> fm.Color:
    r, g, b, a = _COLORS[name]
    return fm.Color(r=r, g=g, b=b, a=a)


def _pose(x: float = 0.0, y: float = 0.0) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=float(x), y=float(y), z=_Z), orientation=fm.Quaternion(w=1.0))


def _points(xy: Any) -> list[fm.Point3]:
    return [fm.Point3(x=float(x), y=float(y), z=_Z) for x, y in np.asarray(xy, dtype=float).reshape(-1, 2)]


def _line(kind: Any, xy: Any, color: str, thickness: float) -> fm.LinePrimitive:
    """A line through ``xy`` (n, 2) m, or through a list of ``foxglove.Point3`` as they are."""
    points = xy if isinstance(xy, list) and xy and isinstance(xy[0], fm.Point3) else _points(xy)
    return fm.LinePrimitive(type=kind, pose=_pose(), thickness=thickness, scale_invariant=False,
                            points=points, color=_color(color))


def _entity(ident: str, stamp: fm.Timestamp, **primitives: Any) -> fm.SceneEntity:
    return fm.SceneEntity(timestamp=stamp, frame_id=FRAME, id=ident, frame_locked=False, **primitives)


def scene_update(geometry: SceneGeometry, theta: Any, *, stamp_ns: int, reference: Any = None,
                 travelled: Any = None, tool: Any = None) -> fm.SceneUpdate:
    """The whole scene at the drive angles ``theta`` (4,) rad (see the module docstring for the entities).

    ``stamp_ns``: the entities' timestamp, ns since the Unix epoch (use the message's log time);
    ``reference``: the current reference point r (2,) m or None; ``travelled``: the travelled tool path
    (n, 2) m (or a list of ``foxglove.Point3``, used as it is) or None; ``tool``: ``fk(theta)`` when the
    caller has it already (saves one FK). Pure; raises what the model's ``fk`` raises for angles without
    a tool position. Encode with ``.encode()`` (protobuf, schema ``foxglove.SceneUpdate``).
    """
    stamp = timestamp(stamp_ns)
    if tool is None:
        anchors, elbows, p = arm_points(geometry.kinematics, theta)
    else:
        anchors, elbows = leg_points(geometry.kinematics, theta)
        p = np.asarray(tool, dtype=float).reshape(2)
    square, pivots, path_line = geometry._static
    base = _entity("base", stamp, lines=square, cylinders=pivots)
    arms = _entity("arms", stamp, lines=[
        _line(fm.LinePrimitiveLineType.LineStrip, [anchors[i], elbows[i], p], "proximal", _THICK_ARM)
        for i in range(4)], spheres=[
        fm.SpherePrimitive(pose=_pose(bx, by), size=fm.Vector3(x=_ELBOW, y=_ELBOW, z=_ELBOW), color=_color("elbow"))
        for bx, by in elbows])
    platform = _entity("platform", stamp, cylinders=[
        fm.CylinderPrimitive(pose=_pose(p[0], p[1]), size=fm.Vector3(x=_PLATFORM[0], y=_PLATFORM[1], z=_PLATFORM[2]),
                             bottom_scale=1.0, top_scale=1.0, color=_color("platform"))], spheres=[
        fm.SpherePrimitive(pose=_pose(p[0], p[1]), size=fm.Vector3(x=_TOOL, y=_TOOL, z=_TOOL), color=_color("tool"))])
    ref_spheres = []
    if reference is not None:
        rx, ry = np.asarray(reference, dtype=float).reshape(2)
        if math.isfinite(rx) and math.isfinite(ry):
            ref_spheres.append(fm.SpherePrimitive(pose=_pose(rx, ry), color=_color("reference"),
                                                  size=fm.Vector3(x=_REF_POINT, y=_REF_POINT, z=_REF_POINT)))
    ref = _entity("reference", stamp, spheres=ref_spheres, lines=path_line)
    entities = [base, arms, platform, ref]
    if travelled is not None:
        entities.append(_entity("travelled", stamp, lines=[
            _line(fm.LinePrimitiveLineType.LineStrip, travelled, "travelled", _THICK_PATH)]
            if len(travelled) > 1 else []))
    return fm.SceneUpdate(entities=entities)


def tool_transform(tool: Any, *, stamp_ns: int) -> fm.FrameTransform:
    """``foxglove.FrameTransform`` :data:`FRAME` -> :data:`TOOL_FRAME`: translation the tool point (2,) m,
    no rotation (a 3D panel can follow the tool with it). Pure."""
    x, y = np.asarray(tool, dtype=float).reshape(2)
    return fm.FrameTransform(timestamp=timestamp(stamp_ns), parent_frame_id=FRAME, child_frame_id=TOOL_FRAME,
                             translation=fm.Vector3(x=float(x), y=float(y), z=_Z),
                             rotation=fm.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


class SceneFeed:
    """Cycle records -> a scene update every 1/``rate`` s of loop time (decimation), with the travelled path.

    :meth:`offer` takes every record (CYCLE_DTYPE) in order; it returns a ``SceneUpdate`` when one is due
    (the first record, then whenever ``t_deadline`` has advanced by 1/``rate`` since the last one), else
    None. The travelled path is the FK tool point of each update (the last ``trail`` of them, bounded
    memory). Records whose angles have no tool position (non-finite, elbows on one line) are skipped and
    counted in :attr:`skipped`. :attr:`last_tool` is the tool point of the last update (for
    :func:`tool_transform`). One feed per consumer (the recorder's and the live server's decimate on their
    own). Not RT.
    """

    def __init__(self, geometry: SceneGeometry, rate: float, trail: int = TRAIL_POINTS) -> None:
        if not rate > 0 or not math.isfinite(rate):
            raise ValueError(f"scene rate must be a positive number of Hz, got {rate!r}")
        self.geometry = geometry
        self.period = 1.0 / float(rate)
        self._trail: deque[fm.Point3] = deque(maxlen=max(2, int(trail)))   # built once each, not per update
        self._next: float | None = None
        self.skipped = 0
        self.updates = 0
        self.last_tool: np.ndarray | None = None

    #: the recording's channels it feeds (:class:`rtctrl.recording.writer.NativeFeed`)
    topics: tuple[str, ...] = (SCENE_TOPIC, TF_TOPIC)

    def messages(self, rec: np.void, stamp_ns: int) -> list[tuple[str, bytes]]:
        """For the recorder: the encoded scene and tool transform of ``rec`` when due, else []."""
        update = self.offer(rec, stamp_ns)
        if update is None or self.last_tool is None:
            return []
        return [(SCENE_TOPIC, update.encode()), (TF_TOPIC, tool_transform(self.last_tool, stamp_ns=stamp_ns).encode())]

    def offer(self, rec: np.void, stamp_ns: int) -> fm.SceneUpdate | None:
        """The scene of ``rec`` when due (``stamp_ns``: its time, ns since the Unix epoch), else None."""
        t = float(rec["t_deadline"])
        if self._next is not None and t < self._next:
            return None
        # keep the phase (updates every period on the dot); after a gap of a period or more, restart here
        nxt = t + self.period if self._next is None or t - self._next >= self.period else self._next + self.period
        theta = rec["theta"]
        try:
            if not np.all(np.isfinite(theta)):
                raise ValueError("non-finite drive angles")
            tool = arm_points(self.geometry.kinematics, theta)[2]
            if not np.all(np.isfinite(tool)):
                raise ValueError("no tool position")
        except Exception:  # noqa: BLE001 - the model's errors (singular pose) and bad angles: no scene now
            self.skipped += 1
            return None
        self._next = nxt
        self._trail.append(fm.Point3(x=float(tool[0]), y=float(tool[1]), z=_Z))
        self.last_tool = tool
        self.updates += 1
        return scene_update(self.geometry, theta, stamp_ns=stamp_ns, reference=rec["r"],
                            travelled=list(self._trail), tool=tool)
