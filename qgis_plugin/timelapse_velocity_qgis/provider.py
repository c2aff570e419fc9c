"""The Processing provider ``timelapsevelocity``: one algorithm per user verb."""

from __future__ import annotations

import os

from qgis.core import QgsProcessingProvider
from qgis.PyQt.QtGui import QIcon

from .algorithms import ALGORITHMS

PROVIDER_ID = "timelapsevelocity"
ICON = os.path.join(os.path.dirname(os.path.abspath(__file__)), "icon.png")


class TimelapseVelocityProvider(QgsProcessingProvider):
    """Algorithms: run project, register camera, track, compute velocities, validate against
    a survey layer, export monthly rasters, load results (ids ``timelapsevelocity:<name>``)."""

    def id(self):
        return PROVIDER_ID

    def name(self):
        return "Time-lapse Velocity"

    def longName(self):  # noqa: N802 (QGIS API name)
        from . import plugin_version

        return f"Time-lapse Velocity {plugin_version()}"

    def icon(self):
        return QIcon(ICON) if os.path.isfile(ICON) else QgsProcessingProvider.icon(self)

    def loadAlgorithms(self):  # noqa: N802 (QGIS API name)
        for cls in ALGORITHMS:
            self.addAlgorithm(cls())
