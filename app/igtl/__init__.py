"""The OpenIGTLink bridge to 3D Slicer and PLUS (docs/slicer.md): :class:`IgtlBridge` serves the
robot's transforms, status and meshes and takes POINT lists as task proposals; the device names
and the messages pyigtl lacks are in :mod:`.messages`."""

from .bridge import IgtlBridge
from .messages import DEVICES

__all__ = ["DEVICES", "IgtlBridge"]
