"""The live 3D scene (viser): :mod:`.scene` keeps it in step with the running robot, :mod:`.geometry`
computes what it draws."""

from .scene import PortInUse, SceneHandles, Viewer, check_port_free

__all__ = ["PortInUse", "SceneHandles", "Viewer", "check_port_free"]
