"""ROS 2 message definitions (ros2msg text, as `ros2 bag record` stores them in MCAP) and the
ROS-to-memscal frame conversions.

ROS (REP 103, REP 105): body frames are FLU (x forward, y left, z up), world frames ENU;
``sensor_msgs/Imu.orientation`` and ``nav_msgs/Odometry.pose.pose.orientation`` rotate body
(FLU) vectors into ENU; ``Odometry.twist`` is in the child (body) frame. memscal: FRD body,
NED navigation frame, ``quat_bn`` rotating FRD into NED. Both conversions are half turns:
FLU <-> FRD is 180 deg about x (y and z change sign); ENU <-> NED swaps x and y and negates z
(180 deg about (1, 1, 0)/sqrt 2). So ``quat_bn = Q_NED_ENU * q_ros * Q_FLU_FRD``.

GNSS velocities (twist_to_ned): ``geometry_msgs/TwistStamped`` and
``TwistWithCovarianceStamped`` from GNSS drivers (nmea_navsat_driver ``/vel``, ublox
``/fix_velocity``) hold the ENU velocity, m/s; an Odometry twist is in its child frame (FLU
body, rotated into ENU by the pose orientation), or in ENU where ``child_frame_id`` is empty
or equals ``header.frame_id``.

Public names: IMU_MSGDEF, NAVSATFIX_MSGDEF, ODOMETRY_MSGDEF, TWISTSTAMPED_MSGDEF,
TWISTCOVSTAMPED_MSGDEF, flu_to_frd, enu_to_ned, quat_bn_from_ros, quat_ros_from_bn,
twist_to_ned
"""

from __future__ import annotations

import math

import numpy as np

from memscal.nav.transform import quat_mult, quat_to_dcm

_SEP = "=" * 80 + "\n"
_HEADER = ("MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n" + _SEP +
           "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n")
_QUAT = "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
_VEC3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
_TWIST = "MSG: geometry_msgs/Twist\ngeometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n"
_TWIST_COV = ("MSG: geometry_msgs/TwistWithCovariance\ngeometry_msgs/Twist twist\n"
              "float64[36] covariance\n")

IMU_MSGDEF = (
    "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\n"
    "float64[9] orientation_covariance\ngeometry_msgs/Vector3 angular_velocity\n"
    "float64[9] angular_velocity_covariance\ngeometry_msgs/Vector3 linear_acceleration\n"
    "float64[9] linear_acceleration_covariance\n" + _SEP + _HEADER + _SEP + _QUAT + _SEP + _VEC3)

NAVSATFIX_MSGDEF = (
    "std_msgs/Header header\nsensor_msgs/NavSatStatus status\nfloat64 latitude\n"
    "float64 longitude\nfloat64 altitude\nfloat64[9] position_covariance\n"
    "uint8 position_covariance_type\n" + _SEP + _HEADER + _SEP +
    "MSG: sensor_msgs/NavSatStatus\nint8 status\nuint16 service\n")

ODOMETRY_MSGDEF = (
    "std_msgs/Header header\nstring child_frame_id\n"
    "geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist\n" + _SEP +
    _HEADER + _SEP +
    "MSG: geometry_msgs/PoseWithCovariance\ngeometry_msgs/Pose pose\nfloat64[36] covariance\n" +
    _SEP + "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\n"
    "geometry_msgs/Quaternion orientation\n" + _SEP +
    "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n" + _SEP + _QUAT + _SEP +
    "MSG: geometry_msgs/TwistWithCovariance\ngeometry_msgs/Twist twist\n"
    "float64[36] covariance\n" + _SEP + _TWIST + _SEP + _VEC3)

TWISTSTAMPED_MSGDEF = ("std_msgs/Header header\ngeometry_msgs/Twist twist\n" + _SEP + _HEADER +
                       _SEP + _TWIST + _SEP + _VEC3)

TWISTCOVSTAMPED_MSGDEF = ("std_msgs/Header header\ngeometry_msgs/TwistWithCovariance twist\n" +
                          _SEP + _HEADER + _SEP + _TWIST_COV + _SEP + _TWIST + _SEP + _VEC3)

_R = math.sqrt(0.5)
#: rotates ENU vectors into NED (a half turn about (1, 1, 0)/sqrt 2)
Q_NED_ENU = np.array([0.0, _R, _R, 0.0])
#: rotates FRD vectors into FLU (a half turn about x)
Q_FLU_FRD = np.array([0.0, 1.0, 0.0, 0.0])
_FLU_FRD = np.array([1.0, -1.0, -1.0])
#: ENU -> NED as a matrix: v_ned = C_NED_ENU v_enu
C_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def flu_to_frd(v: np.ndarray) -> np.ndarray:
    """Body vectors (..., 3) FLU -> FRD (and back: the map is its own inverse)."""
    return np.asarray(v, float) * _FLU_FRD


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """Navigation-frame vectors (..., 3) ENU -> NED (and back)."""
    v = np.asarray(v, float)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def quat_bn_from_ros(q_wxyz: np.ndarray) -> np.ndarray:
    """ROS body(FLU)-to-ENU quaternions [w, x, y, z] (N, 4) -> memscal quat_bn FRD-to-NED."""
    q = quat_mult(quat_mult(Q_NED_ENU, q_wxyz), Q_FLU_FRD)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def quat_ros_from_bn(quat_bn: np.ndarray) -> np.ndarray:
    """memscal quat_bn (N, 4) -> ROS body(FLU)-to-ENU [w, x, y, z] (inverse of the above)."""
    conj = np.array([1.0, -1.0, -1.0, -1.0])
    q = quat_mult(quat_mult(Q_NED_ENU * conj, quat_bn), Q_FLU_FRD * conj)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def twist_to_ned(linear: np.ndarray, cov: np.ndarray, q_ros: np.ndarray,
                 in_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ROS ``twist.linear`` (N, 3), m/s, and its covariance's linear block (N, 3, 3), m^2/s^2
    -> (NED velocity (N, 3), NED covariance (N, 3, 3)). ``in_world`` (N,) bool: the twist is
    in the ENU world frame; else in the FLU body, rotated by ``q_ros`` (N, 4) (body-to-ENU
    [w, x, y, z], as Odometry's pose orientation)."""
    linear, cov = np.asarray(linear, float), np.asarray(cov, float)
    c = np.repeat(C_NED_ENU[None], linear.shape[0], axis=0)
    body = ~np.asarray(in_world, bool)
    if body.any():  # C_bn (FRD -> NED) times FLU -> FRD
        c[body] = quat_to_dcm(quat_bn_from_ros(np.asarray(q_ros, float)[body])) * _FLU_FRD
    return (np.einsum("kij,kj->ki", c, linear),
            np.einsum("kij,kjl,kml->kim", c, cov, c))
