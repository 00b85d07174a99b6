"""ROS 2 bags: written with mcap-ros2-support, imported without ROS. Frames are checked on a
rotation whose sign would reveal a mistake (ENU/FLU -> NED/FRD), and a simulated log goes
through export -> bag -> `memscal import ros2` and back."""

import math
from dataclasses import replace

import numpy as np
import pytest
from mcap_ros2.writer import Writer as Ros2Writer

from conftest import cached_simulation
from memscal.cli.main import main
from memscal.errors import MemscalError
from memscal.importers import ros2_msgs as M
from memscal.importers.ros2 import Ros2Topics, export_ros2, import_ros2, list_topics
from memscal.io.reader import read_log
from memscal.nav import earth
from memscal.nav.transform import euler_to_quat, quat_to_euler

D = math.radians


def _zyx_quat(roll, pitch, yaw):
    """Z-Y-X Euler angles -> quaternion [w, x, y, z] (frame-agnostic formula)."""
    return euler_to_quat(roll, pitch, yaw)


def _write_bag(path, n=60, rate=100.0, dlat_deg=1e-6):
    """A car heading 30 deg east of north, nose 10 deg up, rolled 5 deg right, turning right
    at 0.2 rad/s, at 10 m/s forward: written the ROS way (ENU world, FLU body)."""
    # in ROS terms: yaw is counter-clockwise from east (90 - 30 = 60 deg), a nose-up pitch is
    # a negative rotation about the left (y) axis, a right-side-down roll is positive about x
    q_ros = _zyx_quat(D(5.0), D(-10.0), D(60.0))
    with open(path, "wb") as f:
        w = Ros2Writer(f)
        imu = w.register_msgdef("sensor_msgs/msg/Imu", M.IMU_MSGDEF)
        fix = w.register_msgdef("sensor_msgs/msg/NavSatFix", M.NAVSATFIX_MSGDEF)
        odom = w.register_msgdef("nav_msgs/msg/Odometry", M.ODOMETRY_MSGDEF)
        for k in range(n):
            ns = 1_700_000_000 * 10**9 + k * round(1e9 / rate)  # exact integer stamps
            stamp = {"sec": ns // 10**9, "nanosec": ns % 10**9}
            header = {"stamp": stamp, "frame_id": "imu"}
            v3 = lambda x, y, z: {"x": x, "y": y, "z": z}  # noqa: E731
            w.write_message("/imu/data", imu, {
                "header": header,
                "orientation": {"w": q_ros[0], "x": q_ros[1], "y": q_ros[2], "z": q_ros[3]},
                "orientation_covariance": [0.0] * 9,
                # turning right = clockwise seen from above = negative about z up
                "angular_velocity": v3(0.01, 0.02, -0.2), "angular_velocity_covariance": [0.0] * 9,
                # at rest on a level road a ROS IMU reads +g on z (up)
                "linear_acceleration": v3(0.3, -0.1, 9.81),
                "linear_acceleration_covariance": [0.0] * 9}, ns, ns, k)
            w.write_message("/ins/fix", fix, {
                "header": header, "status": {"status": 2, "service": 1},
                "latitude": 55.75 + dlat_deg * k, "longitude": 37.6, "altitude": 150.0,
                "position_covariance": [0.04, 0, 0, 0, 0.01, 0, 0, 0, 0.09],
                "position_covariance_type": 2}, ns, ns, k)
            w.write_message("/ins/odom", odom, {
                "header": header, "child_frame_id": "base_link",
                "pose": {"pose": {"position": v3(0.0, 0.0, 0.0),
                                  "orientation": {"w": q_ros[0], "x": q_ros[1], "y": q_ros[2],
                                                  "z": q_ros[3]}},
                         "covariance": [0.0] * 36},
                "twist": {"twist": {"linear": v3(10.0, 0.0, 0.0), "angular": v3(0.0, 0.0, 0.0)},
                          "covariance": [0.0] * 36}}, ns, ns, k)
        w.finish()


def test_frames_are_converted_with_the_right_signs(tmp_path):
    bag = tmp_path / "car.mcap"
    _write_bag(bag)
    parts = import_ros2(bag, Ros2Topics("/imu/data", "/ins/fix", "/ins/odom"), 100.0)
    mems, ref = parts["mems"], parts["reference"]
    dt = 0.01
    # FLU -> FRD: y and z change sign; a right turn is +z in FRD; gravity reads -g on FRD z
    np.testing.assert_allclose(mems.dtheta_rad / dt, [[0.01, -0.02, 0.2]] * 60, atol=1e-9)
    np.testing.assert_allclose(mems.dvel_m_s / dt, [[0.3, 0.1, -9.81]] * 60, atol=1e-9)
    # attitude: heading 30 deg east of north, pitch 10 deg nose up, roll 5 deg right down
    np.testing.assert_allclose(np.degrees(quat_to_euler(ref.quat_bn)), [[5.0, 10.0, 30.0]] * 60,
                               atol=1e-9)
    # 10 m/s forward in the body: north and east positive, climbing (down negative)
    c10, s10 = math.cos(D(10)), math.sin(D(10))
    np.testing.assert_allclose(ref.vel_ned_m_s,
                               [[10 * c10 * math.cos(D(30)), 10 * c10 * math.sin(D(30)),
                                 -10 * s10]] * 60, atol=1e-9)
    # NavSatFix covariance is ENU: sigma east 0.2, north 0.1, up 0.3 -> N, E, D
    np.testing.assert_allclose(ref.pos_sigma_m, [[0.1, 0.2, 0.3]] * 60, atol=1e-12)
    assert ref.lat_rad[1] - ref.lat_rad[0] == pytest.approx(D(1e-6), rel=1e-6)
    assert mems.time_s[0] == pytest.approx(1_700_000_000.0, abs=1e-6)


def test_imu_attitude_source_takes_velocity_from_the_fixes(tmp_path):
    # 10 m/s north: latitude steps of 10 m / (M + h) per 0.1 s... here per 10 ms sample
    m, _ = earth.principal_radii(D(55.75))
    bag = tmp_path / "imu_att.mcap"
    _write_bag(bag, dlat_deg=math.degrees(10.0 * 0.01 / (m + 150.0)))
    ref = import_ros2(bag, Ros2Topics("/imu/data", "/ins/fix", "/imu/data"), 100.0)["reference"]
    np.testing.assert_allclose(np.degrees(quat_to_euler(ref.quat_bn)), [[5.0, 10.0, 30.0]] * 60,
                               atol=1e-9)
    # central differences of positions 0.1 m apart: the latitude's float64 rounding (1e-15
    # rad = 6 nm) over 20 ms gives < 1e-5 m/s
    np.testing.assert_allclose(ref.vel_ned_m_s, [[10.0, 0.0, 0.0]] * 60, atol=2e-5)


def test_round_trip_of_a_simulated_log(tmp_path, capsys):
    orig = cached_simulation("gkv10-bench", 2, driving_s=120.0, stationary_s=10.0).log
    bag = tmp_path / "sim.mcap"
    export_ros2(orig, bag)
    topics = list_topics(bag)
    assert topics["/imu/data"] == ("sensor_msgs/msg/Imu", len(orig.mems))
    out = tmp_path / "back.mcap"
    code = main(["import", "ros2", str(bag), "--out", str(out), "--mems-topic", "/imu/data",
                 "--reference-fix-topic", "/reference/fix", "--reference-attitude-topic",
                 "/reference/odom", "--reference-imu-topic", "/reference/imu", "--gnss-topic",
                 "/gnss/fix", "--mems-rate-hz", "200", "--reference-imu-rate-hz", "100",
                 "--time-base", "sim", "--estimate-offset"])
    captured = capsys.readouterr()
    assert code == 0, captured.out
    assert "import ros2: decode" in captured.err            # progress was shown
    log = read_log(out)
    # stamps are integer ns: times within 0.5 ns
    np.testing.assert_allclose(log.mems.time_s, orig.mems.time_s, rtol=0, atol=6e-10)
    # rate * dt with dt from ns stamps (5 ms +- 1 ns): relative 2e-7 of an increment
    np.testing.assert_allclose(log.mems.dtheta_rad, orig.mems.dtheta_rad, rtol=5e-7,
                               atol=1e-15)
    np.testing.assert_allclose(log.mems.dvel_m_s, orig.mems.dvel_m_s, rtol=5e-7, atol=1e-15)
    np.testing.assert_allclose(log.reference_imu.dtheta_rad, orig.reference_imu.dtheta_rad,
                               rtol=5e-7, atol=1e-15)
    r, o = log.reference, orig.reference
    np.testing.assert_allclose(r.lat_rad, o.lat_rad, rtol=0, atol=1e-15)
    np.testing.assert_allclose(r.lon_rad, o.lon_rad, rtol=0, atol=1e-15)
    np.testing.assert_allclose(r.height_m, o.height_m, rtol=0, atol=1e-9)
    np.testing.assert_allclose(r.vel_ned_m_s, o.vel_ned_m_s, rtol=0, atol=1e-12)
    assert np.max(1 - np.abs(np.sum(r.quat_bn * o.quat_bn, axis=1))) < 1e-14
    np.testing.assert_allclose(log.gnss.lat_rad, orig.gnss.lat_rad, rtol=0, atol=1e-15)
    # the simulated MEMS and reference IMU share one clock: the estimated offset is ~0
    assert abs(log.metadata.mems_time_offset_s) < 2e-4


def test_a_bag_cut_while_recording_imports_up_to_the_cut(tmp_path):
    orig = cached_simulation("gkv10-bench", 2, driving_s=120.0, stationary_s=10.0).log
    bag = tmp_path / "sim.mcap"
    export_ros2(orig, bag)
    cut = tmp_path / "cut.mcap"
    data = bag.read_bytes()
    # the exporter writes the MEMS topic first: a quarter of the file is part of it, no
    # summary, and the last chunk cut in half
    cut.write_bytes(data[:len(data) // 4])
    topics = list_topics(cut)
    assert 0 < topics["/imu/data"][1] < len(orig.mems)
    parts = import_ros2(cut, Ros2Topics("/imu/data"), 200.0)
    n = len(parts["mems"])
    assert n == topics["/imu/data"][1]
    np.testing.assert_allclose(parts["mems"].dtheta_rad, orig.mems.dtheta_rad[:n], rtol=5e-7,
                               atol=1e-15)


def test_missing_topic_lists_what_the_bag_has(tmp_path, capsys):
    bag = tmp_path / "car.mcap"
    _write_bag(bag, n=5)
    assert main(["import", "ros2", str(bag), "--out", str(tmp_path / "x.mcap"), "--mems-topic",
                 "/imu", "--reference-fix-topic", "/ins/fix", "--reference-attitude-topic",
                 "/ins/odom"]) == 2
    err = capsys.readouterr().err
    assert "no topic '/imu' (for mems)" in err and "/imu/data (sensor_msgs/msg/Imu)" in err
    assert main(["import", "ros2", str(bag), "--out", str(tmp_path / "x.mcap"), "--mems-topic",
                 "/ins/fix", "--reference-fix-topic", "/ins/fix", "--reference-attitude-topic",
                 "/ins/odom"]) == 2
    assert "topic /ins/fix is sensor_msgs/msg/NavSatFix; mems needs" in capsys.readouterr().err
    assert main(["import", "ros2", str(bag), "--list-topics"]) == 0
    assert "/ins/odom" in capsys.readouterr().out


def _write_gnss_bag(path, n=10, rate=10.0):
    """GNSS fixes at 10 Hz with velocities on several topics, 20 ms after each fix (within
    half the fix interval), the one after fix 3 missing: TwistStamped and
    TwistWithCovarianceStamped in ENU (east 3, north 4, up 0.5 m/s), Odometry with its twist
    in ENU (child frame = header frame) and in the body (FLU, 10 m/s forward, the attitude
    of _write_bag), TwistStamped 60 ms late and 5 s late, an Odometry body twist without
    orientation."""
    q_ros = _zyx_quat(D(5.0), D(-10.0), D(60.0))
    v3 = lambda x, y, z: {"x": x, "y": y, "z": z}  # noqa: E731
    quat = lambda q: {"w": q[0], "x": q[1], "y": q[2], "z": q[3]}  # noqa: E731
    enu, zero = v3(3.0, 4.0, 0.5), v3(0.0, 0.0, 0.0)
    cov_enu = [0.0] * 36
    cov_enu[0], cov_enu[7], cov_enu[14] = 0.04, 0.01, 0.09   # sigma east 0.2, north 0.1, up 0.3
    cov_iso = [0.0] * 36
    cov_iso[0] = cov_iso[7] = cov_iso[14] = 0.01

    def odom(header, child, q, lin, cov):
        return {"header": header, "child_frame_id": child,
                "pose": {"pose": {"position": zero, "orientation": quat(q)},
                         "covariance": [0.0] * 36},
                "twist": {"twist": {"linear": lin, "angular": zero}, "covariance": cov}}

    with open(path, "wb") as f:
        w = Ros2Writer(f)
        imu = w.register_msgdef("sensor_msgs/msg/Imu", M.IMU_MSGDEF)
        fix = w.register_msgdef("sensor_msgs/msg/NavSatFix", M.NAVSATFIX_MSGDEF)
        tw = w.register_msgdef("geometry_msgs/msg/TwistStamped", M.TWISTSTAMPED_MSGDEF)
        twc = w.register_msgdef("geometry_msgs/msg/TwistWithCovarianceStamped",
                                M.TWISTCOVSTAMPED_MSGDEF)
        od = w.register_msgdef("nav_msgs/msg/Odometry", M.ODOMETRY_MSGDEF)

        def put(topic, schema, ns, make):
            header = {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9}, "frame_id": "gps"}
            w.write_message(topic, schema, make(header), ns, ns)

        t0 = 1_700_000_000 * 10**9
        for k in range(n * 10):
            put("/imu/data", imu, t0 + k * 10_000_000, lambda h: {
                "header": h, "orientation": quat((1.0, 0.0, 0.0, 0.0)),
                "orientation_covariance": [-1.0] + [0.0] * 8, "angular_velocity": zero,
                "angular_velocity_covariance": [0.0] * 9,
                "linear_acceleration": v3(0.0, 0.0, 9.81),
                "linear_acceleration_covariance": [0.0] * 9})
        for k in range(n):
            ns = t0 + k * round(1e9 / rate)
            put("/gnss/fix", fix, ns, lambda h, k=k: {
                "header": h, "status": {"status": 2, "service": 1},
                "latitude": 55.75 + 1e-6 * k, "longitude": 37.6, "altitude": 150.0,
                "position_covariance": [0.0004, 0, 0, 0, 0.0004, 0, 0, 0, 0.0009],
                "position_covariance_type": 2})
            for topic, late_ns in (("/gnss/vel_late", 60_000_000), ("/gnss/vel_5s", 5 * 10**9)):
                put(topic, tw, ns + late_ns,
                    lambda h: {"header": h, "twist": {"linear": enu, "angular": zero}})
            if k == 3:
                continue
            ns += 20_000_000
            put("/gnss/vel", tw, ns,
                lambda h: {"header": h, "twist": {"linear": enu, "angular": zero}})
            put("/gnss/vel_cov", twc, ns, lambda h: {
                "header": h, "twist": {"twist": {"linear": enu, "angular": zero},
                                       "covariance": cov_enu}})
            put("/gnss/odom_enu", od, ns, lambda h: odom(h, "gps", (1.0, 0, 0, 0), enu, cov_enu))
            put("/gnss/odom_body", od, ns,
                lambda h: odom(h, "base_link", q_ros, v3(10.0, 0.0, 0.0), cov_iso))
            put("/gnss/odom_noq", od, ns,
                lambda h: odom(h, "base_link", (0.0, 0, 0, 0), v3(10.0, 0.0, 0.0), cov_iso))
        w.finish()


@pytest.fixture(scope="module")
def gnss_bag(tmp_path_factory):
    bag = tmp_path_factory.mktemp("gnss") / "gnss.mcap"
    _write_gnss_bag(bag)
    return bag


def _gnss(bag, velocity_topic):
    topics = Ros2Topics("/imu/data", gnss="/gnss/fix", gnss_velocity=velocity_topic)
    return import_ros2(bag, topics, 100.0)["gnss"]


def test_gnss_velocity_topics_arrive_in_ned(gnss_bag):
    has = np.arange(10) != 3                 # no velocity within 50 ms of fix 3
    for topic in ("/gnss/vel", "/gnss/vel_cov", "/gnss/odom_enu"):
        g = _gnss(gnss_bag, topic)
        # ENU (east 3, north 4, up 0.5) -> NED (north 4, east 3, down -0.5)
        np.testing.assert_array_equal(g.vel_ned_m_s[has], [[4.0, 3.0, -0.5]] * 9)
        assert np.all(np.isnan(g.vel_ned_m_s[3])), topic
        # a fix without a velocity: no sigmas (they would be NaN)
        assert g.vel_sigma_m_s is None, topic
        np.testing.assert_allclose(g.pos_sigma_m, [[0.02, 0.02, 0.03]] * 10, atol=1e-15)
    # the Odometry twist in its child (body) frame: 10 m/s forward, heading 30 deg east of
    # north, nose 10 deg up: north and east positive, climbing
    g = _gnss(gnss_bag, "/gnss/odom_body")
    c10, s10 = math.cos(D(10)), math.sin(D(10))
    np.testing.assert_allclose(g.vel_ned_m_s[has], [[10 * c10 * math.cos(D(30)),
                                                     10 * c10 * math.sin(D(30)),
                                                     -10 * s10]] * 9, atol=1e-9)
    # the nearest stamp within half the fix interval: 60 ms after fix k is 40 ms before
    # fix k + 1; none for fix 0
    late = _gnss(gnss_bag, "/gnss/vel_late").vel_ned_m_s
    assert np.all(np.isnan(late[0]))
    np.testing.assert_array_equal(late[1:], [[4.0, 3.0, -0.5]] * 9)
    # velocities 5 s after the fixes: none at all
    assert _gnss(gnss_bag, "/gnss/vel_5s").vel_ned_m_s is None
    assert _gnss(gnss_bag, None).vel_ned_m_s is None


def test_gnss_velocity_covariance_gives_ned_sigmas(tmp_path):
    """A velocity after every fix: the ENU covariance diagonal becomes N, E, D sigmas; an
    isotropic body-frame covariance stays isotropic through the rotation."""
    bag = tmp_path / "all.mcap"
    _write_gnss_bag(bag, n=3)                            # fixes 0, 1, 2: all have a velocity
    g = _gnss(bag, "/gnss/vel_cov")
    np.testing.assert_array_equal(g.vel_ned_m_s, [[4.0, 3.0, -0.5]] * 3)
    np.testing.assert_allclose(g.vel_sigma_m_s, [[0.1, 0.2, 0.3]] * 3, rtol=1e-15)
    np.testing.assert_allclose(_gnss(bag, "/gnss/odom_enu").vel_sigma_m_s, [[0.1, 0.2, 0.3]] * 3,
                               rtol=1e-15)
    np.testing.assert_allclose(_gnss(bag, "/gnss/odom_body").vel_sigma_m_s, [[0.1] * 3] * 3,
                               rtol=1e-12)
    assert _gnss(bag, "/gnss/vel").vel_sigma_m_s is None     # TwistStamped: no covariance


def test_gnss_velocity_errors(gnss_bag):
    with pytest.raises(MemscalError, match="needs the GNSS fix topic"):
        import_ros2(gnss_bag, Ros2Topics("/imu/data", gnss_velocity="/gnss/vel"))
    with pytest.raises(MemscalError, match="topic /gnss/fix is sensor_msgs/msg/NavSatFix; "
                                           "gnss_velocity needs"):
        _gnss(gnss_bag, "/gnss/fix")
    with pytest.raises(MemscalError, match="/gnss/odom_noq: an Odometry twist in its child "
                                           "frame needs the pose orientation"):
        _gnss(gnss_bag, "/gnss/odom_noq")


@pytest.mark.slow
def test_gnss_only_round_trip_with_velocity(tmp_path, capsys):
    """A GNSS-only log (no reference INS) -> bag with TwistWithCovarianceStamped velocities
    -> `memscal import ros2 --gnss-velocity-topic`: the NED velocities and sigmas back."""
    orig = cached_simulation("gkv10-bench", 2, driving_s=120.0, stationary_s=10.0).log
    orig = replace(orig, reference=None, reference_imu=None)
    bag = tmp_path / "gnss_only.mcap"
    export_ros2(orig, bag, gnss_velocity_topic="/gnss/vel")
    assert list_topics(bag)["/gnss/vel"] == ("geometry_msgs/msg/TwistWithCovarianceStamped",
                                             len(orig.gnss))
    out = tmp_path / "back.mcap"
    code = main(["import", "ros2", str(bag), "--out", str(out), "--mems-topic", "/imu/data",
                 "--gnss-topic", "/gnss/fix", "--gnss-velocity-topic", "/gnss/vel",
                 "--mems-rate-hz", "200", "--time-base", "sim", "--quiet"])
    assert code == 0, capsys.readouterr().out
    log = read_log(out)
    g, o = log.gnss, orig.gnss
    assert log.reference is None
    np.testing.assert_array_equal(g.vel_ned_m_s, o.vel_ned_m_s)   # ENU swap: exact
    np.testing.assert_allclose(g.vel_sigma_m_s, o.vel_sigma_m_s, rtol=1e-15)
    np.testing.assert_allclose(g.lat_rad, o.lat_rad, rtol=0, atol=1e-15)
    # Odometry (twist in ENU: child frame = header frame) and TwistStamped (no sigmas)
    for kind in ("nav_msgs/msg/Odometry", "geometry_msgs/msg/TwistStamped"):
        export_ros2(orig, bag, gnss_velocity_topic="/gnss/vel", gnss_velocity_type=kind)
        back = _gnss(bag, "/gnss/vel")
        np.testing.assert_array_equal(back.vel_ned_m_s, o.vel_ned_m_s)
        assert (back.vel_sigma_m_s is None) == (kind.endswith("TwistStamped"))
