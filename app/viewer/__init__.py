"""The live 3D scene (viser): :mod:`.scene` keeps it in step with the running robot, :mod:`.geometry`
computes what it draws."""

from .scene import PortInUse, SceneHandles, Viewer, check_port_free

PROXY_PATH = "/viewer/"  # where the service serves the scene to browsers (app/viewer/proxy.py)
UPSTREAM_HOST = "127.0.0.1"  # where viser listens, whatever --host says: nothing reaches it but the proxy

__all__ = ["PROXY_PATH", "UPSTREAM_HOST", "PortInUse", "SceneHandles", "Viewer", "check_port_free"]
