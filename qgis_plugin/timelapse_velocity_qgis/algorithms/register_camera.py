"""Register the camera: run the project until the ``register`` stage."""

from __future__ import annotations

from qgis.core import QgsProcessingOutputFile, QgsProcessingOutputNumber

from .base import StageAlgorithm


class RegisterCameraAlgorithm(StageAlgorithm):
    NAME = "registercamera"
    DISPLAY_NAME = "Register camera"
    GROUP, GROUP_ID = "Pipeline steps", "steps"
    UNTIL = "register"
    CAMERA = "CAMERA"
    RMSE_PX = "RMSE_PX"
    N_INLIERS = "N_INLIERS"
    HELP = (
        "Image-to-geometry registration of the reference frame: renders the point "
        "cloud (or DEM + orthophoto) from the approximate camera of project.toml, "
        "matches real and synthetic image, solves PnP + Levenberg-Marquardt and "
        "iterates. Runs the frames and stabilize stages first when needed. Outputs the "
        "registered camera (work/camera.json: K, distortion, R, centre in the project "
        "CRS), its reprojection RMSE (pixels) and the number of inliers."
    )

    def add_stage_outputs(self):
        self.addOutput(QgsProcessingOutputFile(self.CAMERA, "Registered camera (JSON)"))
        self.addOutput(QgsProcessingOutputNumber(self.RMSE_PX, "Reprojection RMSE (px)"))
        self.addOutput(QgsProcessingOutputNumber(self.N_INLIERS, "Inliers"))

    def stage_outputs(self, output_dir, summary):
        reg = summary.get("register", {})
        return {
            self.CAMERA: str(output_dir / "work" / "camera.json"),
            self.RMSE_PX: reg.get("rmse_px"),
            self.N_INLIERS: reg.get("n_inliers"),
        }
