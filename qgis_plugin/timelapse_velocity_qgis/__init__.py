"""Time-lapse Velocity QGIS plugin: a Processing provider over the ``timelapse_velocity`` core.

QGIS calls :func:`classFactory`. When the core package is not importable (plain QGIS
install), the copy vendored in the plugin zip under ``ext/`` is put on ``sys.path``; its
binary dependencies (numpy, OpenCV, rasterio, ...) must be installed in QGIS's Python
(:mod:`.deps` says what is missing and the pip command).
"""

import importlib.util
import os
import sys

EXT_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "ext")


def ensure_core_on_path() -> bool:
    """Make ``timelapse_velocity`` importable (installed package first, else ``ext/``).

    Returns True when the vendored copy was added to ``sys.path``.
    """
    if importlib.util.find_spec("timelapse_velocity") is not None:
        return False
    if os.path.isdir(os.path.join(EXT_DIR, "timelapse_velocity")) and EXT_DIR not in sys.path:
        sys.path.insert(0, EXT_DIR)
        return True
    return False


def classFactory(iface):  # noqa: N802 (QGIS API name)
    """QGIS entry point -> the plugin instance."""
    ensure_core_on_path()
    from .plugin import TimelapseVelocityPlugin

    return TimelapseVelocityPlugin(iface)


def plugin_version() -> str:
    """``version`` from metadata.txt (plugin folder in the zip, repository root in a
    checkout), else the core's version."""
    import configparser

    here = os.path.dirname(os.path.abspath(__file__))
    for folder in (here, os.path.dirname(os.path.dirname(here))):
        path = os.path.join(folder, "metadata.txt")
        if os.path.isfile(path):
            cp = configparser.ConfigParser(interpolation=None)
            cp.read(path, encoding="utf-8")
            if cp.has_option("general", "version"):
                return cp.get("general", "version")
    try:
        from timelapse_velocity import __version__

        return __version__
    except ImportError:
        return "unknown"
