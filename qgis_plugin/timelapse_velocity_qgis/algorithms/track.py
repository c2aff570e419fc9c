"""Track points: run the project until the ``track`` stage."""

from __future__ import annotations

from qgis.core import QgsProcessingOutputFile, QgsProcessingOutputNumber

from .base import StageAlgorithm


class TrackAlgorithm(StageAlgorithm):
    NAME = "track"
    DISPLAY_NAME = "Track points"
    GROUP, GROUP_ID = "Pipeline steps", "steps"
    UNTIL = "track"
    TRACKS = "TRACKS"
    N_TRACKS = "N_TRACKS"
    FRACTION = "FRACTION_TRACKED"
    HELP = (
        "Tracks a grid of points (and the named and survey points) through the "
        "stabilised frames in batches (tracking.method: KLT, or PIPs++ with a "
        "checkpoint). Runs the earlier stages first when needed. Outputs the pixel "
        "tracks (work/tracks.parquet), their number and the fraction of grid points "
        "tracked through a whole batch."
    )

    def add_stage_outputs(self):
        self.addOutput(QgsProcessingOutputFile(self.TRACKS, "Pixel tracks (Parquet)"))
        self.addOutput(QgsProcessingOutputNumber(self.N_TRACKS, "Tracks"))
        self.addOutput(QgsProcessingOutputNumber(self.FRACTION, "Fraction tracked through"))

    def stage_outputs(self, output_dir, summary):
        trk = summary.get("track", {})
        return {
            self.TRACKS: str(output_dir / "work" / "tracks.parquet"),
            self.N_TRACKS: trk.get("n_tracks"),
            self.FRACTION: trk.get("fraction_tracked_through_batch"),
        }
