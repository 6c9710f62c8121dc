"""slam_service.filters (DESIGN.md, Layers): Kalman filter, EKF, consistency tests (notes 4)."""

from slam_service.filters.consistency import (
    ConsistencyError,
    ConsistencyReport,
    chi2_bounds,
    consistency_test,
    nees,
    nis,
)
from slam_service.filters.ekf import (
    EkfError,
    ExtendedKalmanFilter,
    MeasurementModel,
    MotionModel,
    ekf_predict,
    ekf_update,
)
from slam_service.filters.kalman import (
    KalmanError,
    KalmanFilter,
    UpdateResult,
    kalman_predict,
    kalman_update,
)
from slam_service.filters.models import (
    GpsPosition,
    LinearGaussianModel,
    ModelError,
    UnicycleOdometry,
    gps_commanded_motion,
    wrap_heading,
)

__all__ = [
    "ConsistencyError",
    "ConsistencyReport",
    "EkfError",
    "ExtendedKalmanFilter",
    "GpsPosition",
    "KalmanError",
    "KalmanFilter",
    "LinearGaussianModel",
    "MeasurementModel",
    "ModelError",
    "MotionModel",
    "UnicycleOdometry",
    "UpdateResult",
    "chi2_bounds",
    "consistency_test",
    "ekf_predict",
    "ekf_update",
    "gps_commanded_motion",
    "kalman_predict",
    "kalman_update",
    "nees",
    "nis",
    "wrap_heading",
]
