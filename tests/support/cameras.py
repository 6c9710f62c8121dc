"""Real camera calibrations used as test cameras."""

from __future__ import annotations

from slam_service.geometry.camera import CameraModel, RadTan

#: EuRoC MAV cam0 (VI-Sensor MT9M034, 752x480, radial-tangential): the values of the dataset's
#: ``mav0/cam0/sensor.yaml``. Its strong barrel distortion exercises the distortion code in the corners.
EUROC_CAM0 = CameraModel(
    width=752,
    height=480,
    fu=458.654,
    fv=457.296,
    cu=367.215,
    cv=248.375,
    distortion=RadTan(k1=-0.28340811, k2=0.07395907, p1=0.00019359, p2=1.76187114e-05),
)
