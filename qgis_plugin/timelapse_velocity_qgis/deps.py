"""Which Python packages the plugin needs, which are missing, and the pip command to fix it.

The core (``timelapse_velocity``, vendored in the plugin zip) is pure Python; its binary
dependencies must be installed into the Python that QGIS runs, or the environment variable
TIMELAPSE_VELOCITY_PYTHON names another interpreter (a venv) that runs the core in a child
process (recommended where QGIS links the system GDAL/PROJ and the packages are PyPI wheels
that bundle their own). Nothing here needs QGIS except :func:`report_missing`.
"""

from __future__ import annotations

import os
import shutil
import sys

#: (import name, pip requirement) in the order they are checked; the core comes last
#: because importing it fails on the first missing binary dependency.
REQUIREMENTS = (
    ("numpy", "numpy"),
    ("cv2", "opencv-python-headless"),
    ("laspy", "laspy[lazrs]"),
    ("pyproj", "pyproj"),
    ("rasterio", "rasterio"),
    ("pyogrio", "pyogrio"),
    ("geopandas", "geopandas"),
    ("pandas", "pandas"),
    ("pyarrow", "pyarrow"),
    ("timelapse_velocity", "timelapse-velocity"),
)

LOG_TAG = "Time-lapse Velocity"


#: environment variable naming a Python interpreter (e.g. a venv's) that runs the core
EXTERNAL_PYTHON_ENV = "TIMELAPSE_VELOCITY_PYTHON"


def external_python() -> str | None:
    """The interpreter named by TIMELAPSE_VELOCITY_PYTHON, or None (run in QGIS's Python)."""
    value = os.environ.get(EXTERNAL_PYTHON_ENV, "").strip()
    return value or None


def missing_dependencies(*, load: bool = True) -> list[tuple[str, str, str]]:
    """[(import name, pip requirement, error text)] of the requirements QGIS's Python lacks.

    ``load=True`` imports them (catches broken binaries); ``load=False`` only looks them up
    (importlib.util.find_spec), which loads no library: used when the plugin starts.
    """
    import importlib.util

    missing = []
    for module, requirement in REQUIREMENTS:
        try:
            if load:
                importlib.import_module(module)
            elif importlib.util.find_spec(module) is None:
                raise ImportError(f"No module named {module!r}")
        except Exception as exc:  # ImportError, or a broken binary (OSError, AttributeError)
            missing.append((module, requirement, f"{type(exc).__name__}: {exc}"))
    return missing


def qgis_python() -> str:
    """The Python interpreter of this process (QGIS embeds one; ``sys.executable`` is then
    the QGIS binary, so look for ``python3``/``python`` next to ``sys.exec_prefix``)."""
    exe = sys.executable or ""
    if os.path.basename(exe).lower().startswith("python"):
        return exe
    names = (
        ("python.exe", "python3.exe")
        if os.name == "nt"
        else (f"python{sys.version_info.major}.{sys.version_info.minor}", "python3")
    )
    folders = (sys.exec_prefix, os.path.join(sys.exec_prefix, "bin"))
    for folder in folders:
        for name in names:
            cand = os.path.join(folder, name)
            if os.path.isfile(cand):
                return cand
    return shutil.which("python3") or "python3"


def install_command(missing) -> str:
    """The pip command that installs the missing requirements into QGIS's Python."""
    reqs = [r for _, r, _ in missing]
    if any(m == "timelapse_velocity" for m, _, _ in missing) and len(reqs) > 1:
        reqs = [r for r in reqs if r != "timelapse-velocity"]  # the core needs the others
    return f'"{qgis_python()}" -m pip install --user ' + " ".join(
        f'"{r}"' if "[" in r else r for r in reqs
    )


def install_hint(missing) -> str:
    """One paragraph: what is missing and how to install it (empty when nothing is)."""
    if not missing:
        return ""
    names = ", ".join(m for m, _, _ in missing)
    return (
        f"Time-lapse Velocity needs Python packages that QGIS's Python ({qgis_python()}, "
        f"{sys.version.split()[0]}) cannot import: {names}. Install them with\n  "
        f"{install_command(missing)}\n(on Debian/Ubuntu add --break-system-packages, or "
        "point PYTHONPATH at the site-packages of a venv made with "
        "`python3 -m venv --system-site-packages`; on Windows run the command in the "
        f"OSGeo4W shell), then restart QGIS. Or set {EXTERNAL_PYTHON_ENV} to a Python that "
        "has timelapse-velocity installed (e.g. /path/to/venv/bin/python) and the plugin "
        "runs the core there. Details: " + "; ".join(f"{m}: {e}" for m, _, e in missing)
    )


def install_hint_external(python: str) -> str:
    """What to do when the external interpreter cannot run the core."""
    return (
        f"{EXTERNAL_PYTHON_ENV}={python}: that Python must have timelapse-velocity "
        f'installed: "{python}" -m pip install timelapse-velocity (or unset '
        f"{EXTERNAL_PYTHON_ENV} to run in QGIS's Python)"
    )


def report_missing(iface=None) -> list[tuple[str, str, str]]:
    """Check the requirements without loading them (or, with TIMELAPSE_VELOCITY_PYTHON set,
    only log which interpreter runs the core); log the hint to the QGIS message log (and,
    with ``iface``, show a warning in the message bar). Returns the missing ones."""
    from qgis.core import Qgis, QgsMessageLog

    python = external_python()
    if python:
        QgsMessageLog.logMessage(
            f"the core runs in {python} ({EXTERNAL_PYTHON_ENV})", LOG_TAG, Qgis.Info
        )
        return []
    missing = missing_dependencies(load=False)
    if missing:
        hint = install_hint(missing)
        QgsMessageLog.logMessage(hint, LOG_TAG, Qgis.Warning)
        if iface is not None and hasattr(iface, "messageBar"):
            iface.messageBar().pushMessage(
                LOG_TAG,
                "missing Python packages: "
                + ", ".join(m for m, _, _ in missing)
                + f" — install with: {install_command(missing)}",
                level=Qgis.Warning,
                duration=0,
            )
    return missing
