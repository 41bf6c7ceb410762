"""What the bridge says on the wire: device names, the STATUS message pyigtl lacks, and meshes.

OpenIGTLink messages are built with pyigtl's classes (``TransformMessage``, ``StringMessage``,
``PointMessage``, ``PolyDataMessage``; big-endian, CRC-64 as the protocol says). Two gaps of its
0.3.x release are filled here: it has no ``STATUS`` message at all, and its ``StringMessage``
cannot send text outside ASCII (it catches the wrong exception), which an alarm's reason may hold.

Device names follow PLUS (``<From>To<To>`` for transforms) and fit the header's 20 bytes (pyigtl
cuts longer names without a word: a test checks :data:`DEVICES`). Units: mm; frames: the
robot's camera frame is the scene's reference (contract's frame 0).
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass

import numpy as np
from pyigtl import MessageBase, PolyDataMessage, StringMessage, TransformMessage

NAME_BYTES = 20  # the header's device-name field
PLUS_TRANSFORM = re.compile(r"^[A-Z].*To[A-Z].*")  # PLUS's transform names: <From>To<To>
PLUS_SEPARATOR = re.compile(r"(?<=.)To(?=[A-Z])")  # the "To" between the frames ("Tool" is no separator)

# OpenIGTLink STATUS codes (protocol v2, ``igtl_status.h``): those the bridge sends.
STATUS_OK = 1
STATUS_UNKNOWN_ERROR = 2
STATUS_PANIC = 3  # emergency: the robot's fault (e-stop latched)
STATUS_NOT_FOUND = 4  # nothing to send yet (no calibration, no registration)
STATUS_CONFIG_ERROR = 10  # a proposal the robot cannot run as given
STATUS_NOT_READY = 13  # tracking stale or lost


@dataclass(frozen=True)
class Device:
    name: str
    type: str  # the OpenIGTLink message type(s)
    frame: str  # the frame its numbers are in
    meaning: str


# What the robot sends (docs/slicer.md has this table). Every transform also gets a STATUS of the
# same device name: OK when the transform is valid, NOT_READY / NOT_FOUND with the reason otherwise.
DEVICES: tuple[Device, ...] = (
    Device("ToolTipToCamera", "TRANSFORM+STATUS", "camera", "the tracked tool tip (platform axes), every frame"),
    Device("PlatformToCamera", "TRANSFORM+STATUS", "camera", "the tracked platform (T_camera_platform)"),
    Device("SerialBaseToCamera", "TRANSFORM+STATUS", "camera", "T_a of the calibration in force"),
    Device("ModelToCamera", "TRANSFORM+STATUS", "camera", "T_camera_model of the registration in force"),
    Device("RobotMode", "STRING+STATUS", "-", "the mode and its reason (STATUS PANIC in fault)"),
    Device("RobotAlarms", "STRING+STATUS", "-", "unacknowledged alarms, one per line (STATUS OK when none)"),
    Device("ForbiddenRegions", "POLYDATA", "camera", "the forbidden regions in force, as one triangle mesh"),
    Device("BoneModel", "POLYDATA", "model", "the registered bone model's mesh (put it under ModelToCamera)"),
)
TRANSFORMS = tuple(d.name for d in DEVICES if d.type.startswith("TRANSFORM"))


def check_device_name(name: str) -> str:
    """``name`` if it fits the header (ValueError otherwise: pyigtl would silently cut it)."""
    if len(name.encode("utf8")) > NAME_BYTES:
        raise ValueError(f"device name {name!r} is over {NAME_BYTES} bytes: OpenIGTLink would cut it")
    return name


class StatusMessage(MessageBase):
    """OpenIGTLink ``STATUS``: code (uint16), subcode (int64), error name (char[20]), a message
    (NUL-terminated). Not in pyigtl 0.3.x."""

    def __init__(self, code: int = STATUS_OK, message: str = "", error_name: str = "", subcode: int = 0,
                 timestamp: float | None = None, device_name: str | None = None):  # fmt: skip
        super().__init__(timestamp=timestamp, device_name=device_name)
        self._message_type = "STATUS"
        self.code, self.subcode, self.error_name, self.status_string = int(code), int(subcode), error_name, message
        self._valid_message = True

    def content_asstring(self) -> str:
        return f"Code: {self.code} ({self.error_name}) {self.status_string}"

    def _pack_content(self) -> bytes:
        name = self.error_name.encode("utf8")[:NAME_BYTES]
        return struct.pack("> H q 20s", self.code, self.subcode, name) + self.status_string.encode("utf8") + b"\0"

    def _unpack_content(self, content: bytes) -> None:
        self.code, self.subcode, name = struct.unpack("> H q 20s", content[:30])
        self.error_name = name.rstrip(b"\0").decode("utf8", "replace")
        self.status_string = content[30:].split(b"\0", 1)[0].decode("utf8", "replace")


class TextMessage(StringMessage):
    """``STRING`` that sends any text: ASCII when it is, UTF-8 (IANA 106) otherwise."""

    def _pack_content(self) -> bytes:
        try:
            data, encoding = self.string.encode("ascii"), MessageBase.IANA_CHARACTER_SET_ASCII
        except UnicodeEncodeError:
            data, encoding = self.string.encode("utf8"), MessageBase.IANA_CHARACTER_SET_UTF8
        return struct.pack("> H H", encoding, len(data)) + data


def transform_message(name: str, T: np.ndarray, *, timestamp: float) -> TransformMessage:
    """``TRANSFORM`` of ``T`` (4, 4), mm (sent as float32: ~0.1 µm at a metre)."""
    return TransformMessage(np.asarray(T, float), timestamp=timestamp, device_name=check_device_name(name))


def status_message(name: str, code: int, message: str, *, error_name: str = "", timestamp: float | None = None):
    return StatusMessage(code, message, error_name, timestamp=timestamp, device_name=check_device_name(name))


def text_message(name: str, text: str, *, timestamp: float | None = None) -> TextMessage:
    return TextMessage(text, timestamp=timestamp, device_name=check_device_name(name))


class TrianglesMessage(PolyDataMessage):
    """``POLYDATA`` of triangles only: its cell count is the array's length / 4 (pyigtl counts cells
    in a Python loop over the whole array: ~1 s for a million-triangle bone, holding the GIL)."""

    @staticmethod
    def _get_number_of_cells(array_list) -> int:
        return len(array_list) // 4


def polydata_message(name: str, vertices: np.ndarray, faces: np.ndarray, *, timestamp: float | None = None):
    """``POLYDATA`` of a triangle mesh: ``vertices`` (V, 3) mm, ``faces`` (F, 3) indices. Empty
    (no points) clears the model in Slicer. Only points and polygons: pyigtl packs vertices in
    the machine's byte order (a bug), and none are needed for a surface."""
    V = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    F = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    cells = np.hstack([np.full((len(F), 1), 3), F]).astype(np.uint32).ravel()  # VTK cell array: n, i, j, k
    return TrianglesMessage(points=V, polygons=cells if len(F) else None, timestamp=timestamp,
                           device_name=check_device_name(name))  # fmt: skip


def box_mesh(centre: np.ndarray, half_extents: np.ndarray, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 8 corners (8, 3) and 12 outward triangles (12, 3) of a box (mm, its axes ``rotation``)."""
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    V = (signs * np.asarray(half_extents, float)) @ np.asarray(rotation, float).T + np.asarray(centre, float)
    F = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])  # fmt: skip
    return V, F


def region_mesh(region) -> tuple[np.ndarray, np.ndarray]:
    """A triangle mesh (V, 3) mm and (F, 3) of a forbidden region (camera frame)."""
    from app.supervisor.regions import Box, Capsule, Mesh, Sphere, icosphere
    from app.viewer.geometry import capsule_mesh

    if isinstance(region, Sphere):
        m = icosphere(region.centre, region.radius, 2)
        return m.vertices, m.faces
    if isinstance(region, Box):
        return box_mesh(region.centre, region.half_extents, region.rotation)
    if isinstance(region, Capsule):
        return capsule_mesh(region.a, region.b, region.radius)
    if isinstance(region, Mesh):
        return np.asarray(region.vertices, float), np.asarray(region.faces, int)
    raise TypeError(f"no mesh for a region of type {type(region).__name__}")


def merged(meshes: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """One mesh of several: vertices stacked, faces renumbered."""
    if not meshes:
        return np.zeros((0, 3)), np.zeros((0, 3), int)
    offsets = np.cumsum([0] + [len(V) for V, _ in meshes[:-1]])
    return np.vstack([V for V, _ in meshes]), np.vstack([F + o for (_, F), o in zip(meshes, offsets, strict=True)])
