"""The plugin object QGIS holds: registers one Processing provider, removes it on unload."""

from __future__ import annotations

from qgis.core import QgsApplication

from . import deps


class TimelapseVelocityPlugin:
    """QGIS calls initProcessing (qgis_process and desktop) and initGui (desktop only)."""

    def __init__(self, iface=None):
        self.iface = iface
        self.provider = None
        self.missing = []

    def initProcessing(self):  # noqa: N802 (QGIS API name)
        """Register the provider once (safe to call again)."""
        if self.provider is not None:
            return
        from .provider import TimelapseVelocityProvider

        self.missing = deps.report_missing(None)
        self.provider = TimelapseVelocityProvider()
        QgsApplication.processingRegistry().addProvider(self.provider)

    def initGui(self):  # noqa: N802 (QGIS API name)
        """Desktop start: register the provider and show missing packages in the message bar."""
        first = self.provider is None
        self.initProcessing()
        if first and self.missing and self.iface is not None:
            deps.report_missing(self.iface)

    def unload(self):
        """Remove the provider (QGIS deletes it)."""
        if self.provider is not None:
            QgsApplication.processingRegistry().removeProvider(self.provider)
            self.provider = None
