"""PyBullet, imported and connected without the C library's stray prints on stdout/stderr."""

from __future__ import annotations

import contextlib
import os
import pkgutil
import sys


@contextlib.contextmanager
def quiet_fd(fd: int):
    """Silence C-level writes to file descriptor `fd` (1 or 2) for the duration of the block."""
    (sys.stdout if fd == 1 else sys.stderr).flush()
    saved = os.dup(fd)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)


with quiet_fd(2):  # "pybullet build time: ..." on import
    import pybullet
from pybullet_utils.bullet_client import BulletClient  # noqa: E402


class EGLUnavailable(RuntimeError):
    """The EGL renderer plugin does not load on this machine."""


def connect(egl: bool = False) -> BulletClient:
    """A new headless PyBullet client (its own physics server in this process).

    With `egl`, the EGL renderer plugin is loaded at once: it only draws bodies created after it.
    """
    with quiet_fd(1):  # "argv[0]=" on every connect, and the plugin's GL banner
        client = BulletClient(connection_mode=pybullet.DIRECT)
        if egl:
            loader = pkgutil.get_loader("eglRenderer")
            # typeshed types the loader as LoaderProtocol; for an installed module it is a FileLoader
            if loader is None or client.loadPlugin(loader.get_filename(), "_eglRendererPlugin") < 0:  # type: ignore[attr-defined]
                client.disconnect()
                raise EGLUnavailable("the EGL renderer plugin does not load on this machine")
    return client


__all__ = ["BulletClient", "EGLUnavailable", "connect", "pybullet", "quiet_fd"]
