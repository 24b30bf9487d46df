"""Vision estimate of the inertial average optical flow w (eq 6) from a downward camera + IMU.

Usage::

    from services.flow_estimator.estimator import VisionFlowEstimator

    est = VisionFlowEstimator(camera_info_or_intrinsics)
    for image, stamp, gyro, q in frames:       # gyro: (t, wx, wy, wz) since the previous frame
        res = est.process(image, stamp, gyro, q)
        if res is not None and res.valid:
            use(res.w)                          # world NED, (v - v_deck) / h, w_z = -hdot / h
"""
