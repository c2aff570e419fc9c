"""The provider's algorithms, one per user verb (ids ``timelapsevelocity:<NAME>``)."""

from .compute_velocities import ComputeVelocitiesAlgorithm
from .export_rasters import ExportRastersAlgorithm
from .load_results import LoadResultsAlgorithm
from .register_camera import RegisterCameraAlgorithm
from .run_project import RunProjectAlgorithm
from .track import TrackAlgorithm
from .validate_survey import ValidateSurveyAlgorithm

ALGORITHMS = (
    RunProjectAlgorithm,
    RegisterCameraAlgorithm,
    TrackAlgorithm,
    ComputeVelocitiesAlgorithm,
    ValidateSurveyAlgorithm,
    ExportRastersAlgorithm,
    LoadResultsAlgorithm,
)

__all__ = [cls.__name__ for cls in ALGORITHMS] + ["ALGORITHMS"]
