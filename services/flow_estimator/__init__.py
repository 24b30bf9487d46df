"""Vision estimate of the inertial average optical flow w (eq 6) from a downward camera + IMU.

Usage::

    from services.flow_estimator import VisionFlowEstimator

    est = VisionFlowEstimator(camera_info_or_intrinsics)
    for image, stamp, gyro, q in frames:       # gyro: (t, wx, wy, wz) since the previous frame
        res = est.process(image, stamp, gyro, q)
        if res is not None and res.valid:
            use(res.w)                          # world NED, (v - v_deck) / h, w_z = -hdot / h
"""

from .camera import R_BODY_CAMERA_DEFAULT, CameraModel
from .estimator import EstimatorConfig, FlowResult, FlowStatus, VisionFlowEstimator
from .tracking import LKParams

__all__ = [
    "R_BODY_CAMERA_DEFAULT",
    "CameraModel",
    "EstimatorConfig",
    "FlowResult",
    "FlowStatus",
    "LKParams",
    "VisionFlowEstimator",
]
