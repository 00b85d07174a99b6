"""``memscal import FORMAT INPUT... --out LOG.mcap``: convert other tools' logs into a
calibration log, then validate it (as ``memscal inspect``).

Formats (docs/import.md): ``ros2`` (a ROS 2 MCAP bag, topics chosen by flags), ``i2nav``
(KF-GINS/OB_GINS IMU text + .nav truth [+ GNSS file]), ``csv`` (MEMS table with optional
GNSS columns [+ reference table], with a column mapping and units). Exit status: 0 usable
log, 1 log written with errors found by validation, 2 bad input or a fatal validation finding.

Also defines the metadata options shared with ``memscal record``:
add_metadata_options(parser), metadata_kwargs(args).
"""

from __future__ import annotations

import argparse
import math

from memscal.cli.input_options import vec3
from memscal.errors import MemscalError
from memscal.progress import Progress

FORMATS = ("ros2", "i2nav", "csv")

DESCRIPTION = """\
Convert a log from another tool into a calibration log (one MCAP file, docs/log-format.md),
converting units and frames (ROS ENU/FLU -> NED/FRD), then check it like `memscal inspect`.

  ros2   BAG.mcap: --mems-topic (sensor_msgs/Imu), reference from --reference-fix-topic
         (NavSatFix) and --reference-attitude-topic (Odometry or Imu); optional
         --reference-imu-topic, --gnss-topic (NavSatFix) with --gnss-velocity-topic
         (TwistStamped or TwistWithCovarianceStamped in ENU, or Odometry). With GNSS and no
         reference the log is calibrated against the GNSS alone. --list-topics shows what
         the bag holds.
  i2nav  IMU.txt [--nav NAV.nav] [--gnss GNSS.pos] (or IMU.txt NAV.nav [GNSS.pos]):
         KF-GINS/OB_GINS text (IMU: GPS s, dtheta rad, dvel m/s [, odometer]; .nav: week, s,
         lat, lon deg, h, vn ve vd, roll pitch yaw deg; GNSS: s, lat, lon deg, h, sdN sdE
         sdU m). With GNSS and no .nav the log is calibrated against the GNSS alone.
  csv    MEMS.csv [REFERENCE.csv] with a header row; --mems-columns/--reference-columns map
         fields to column names (time,gx,gy,gz,ax,ay,az / time,lat,lon,height,vn,ve,vd,roll,
         pitch,yaw); units by --time-unit, --gyro-unit, --accel-unit, --angle-unit. GNSS
         fixes in MEMS.csv: gnss_lat,gnss_lon,gnss_height [gnss_sd_n,gnss_sd_e,gnss_sd_u]
         [gnss_vn,gnss_ve,gnss_vd [gnss_sd_vn,gnss_sd_ve,gnss_sd_vd]], empty on rows without
         a fix; without REFERENCE.csv the log is calibrated against them alone.

Rates not given are measured from the data. With a reference IMU, --estimate-offset stores
the MEMS-to-reference time offset (angular-rate cross-correlation) in the metadata.
Exit status 0: usable log; 1: written, with validation errors; 2: bad input or fatal.
"""



def add_metadata_options(p: argparse.ArgumentParser) -> None:
    """The unit/set-up metadata options of import and record."""
    g = p.add_argument_group("metadata (docs/log-format.md)")
    g.add_argument("--unit-serial", default="unknown", help="MEMS unit serial number")
    g.add_argument("--imu-model", default="unknown", help="MEMS IMU model, e.g. ADIS16488")
    g.add_argument("--mems-rate-hz", type=float, metavar="HZ",
                   help="nominal MEMS sample rate (import: measured if not given)")
    g.add_argument("--reference-rate-hz", type=float, metavar="HZ",
                   help="nominal reference solution rate")
    g.add_argument("--reference-imu-rate-hz", type=float, metavar="HZ",
                   help="nominal reference IMU rate")
    g.add_argument("--lever-arm-m", type=vec3, default=(0.0, 0.0, 0.0), metavar="X,Y,Z",
                   help="MEMS origin relative to the reference INS, reference body axes FRD, m")
    g.add_argument("--mounting-rpy-deg", type=vec3, default=(0.0, 0.0, 0.0), metavar="R,P,Y",
                   help="roll, pitch, yaw of the MEMS axes relative to the reference body, deg")
    g.add_argument("--stationary-end-s", type=float, metavar="S",
                   help="end of the initial stationary part, s on the log's time base")


def metadata_kwargs(args) -> dict:
    """Metadata keyword arguments from the options of add_metadata_options."""
    return dict(unit_serial=args.unit_serial, imu_model=args.imu_model,
                lever_arm_m=args.lever_arm_m,
                mounting_rpy_rad=tuple(math.radians(x) for x in args.mounting_rpy_deg),
                stationary_end_s=args.stationary_end_s)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "import", help="convert a ROS 2 bag, i2Nav text or CSV log into a calibration log",
        description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("format", choices=FORMATS, help="input format")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="input file(s), see above")
    p.add_argument("--out", metavar="LOG.mcap", help="calibration log to write")
    p.add_argument("--estimate-offset", action="store_true",
                   help="estimate the MEMS time offset to the reference IMU and store it")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    add_metadata_options(p)
    p.add_argument("--time-base", choices=("gps", "unix", "host_monotonic", "sim"),
                   help="what the times count from (default: gps for i2nav/csv, unix for ros2)")
    r = p.add_argument_group("ros2")
    r.add_argument("--list-topics", action="store_true", help="list the bag's topics and exit")
    r.add_argument("--mems-topic", help="MEMS IMU topic (sensor_msgs/msg/Imu)")
    r.add_argument("--mems-frame", choices=("flu", "frd"), default="flu",
                   help="body axes of the MEMS Imu messages (default flu, ROS REP 103)")
    r.add_argument("--reference-fix-topic", help="reference position (sensor_msgs/NavSatFix)")
    r.add_argument("--reference-attitude-topic",
                   help="reference attitude (nav_msgs/Odometry: also its velocity; or Imu)")
    r.add_argument("--reference-imu-topic", help="reference IMU (sensor_msgs/msg/Imu, FLU)")
    r.add_argument("--gnss-topic", help="GNSS fixes (sensor_msgs/msg/NavSatFix)")
    r.add_argument("--gnss-velocity-topic",
                   help="GNSS velocity (geometry_msgs/msg/TwistStamped or "
                        "TwistWithCovarianceStamped, ENU; or nav_msgs/msg/Odometry), matched "
                        "to the fixes by time")
    r.add_argument("--time-source", choices=("header", "log"), default="header",
                   help="message time: header.stamp (default) or the MCAP log time")
    n = p.add_argument_group("i2nav")
    n.add_argument("--nav", metavar="NAV.nav", help="reference solution (.nav, 11 columns)")
    n.add_argument("--gnss", metavar="GNSS.pos",
                   help="GNSS positions (t lat lon h sdN sdE sdU); without --nav the log is "
                        "calibrated against them alone")
    c = p.add_argument_group("csv")
    c.add_argument("--mems-columns", metavar="MAP",
                   help="e.g. time=t,gx=wx,gy=wy,... (also the gnss_* fields)")
    c.add_argument("--reference-columns", metavar="MAP", help="e.g. time=t,lat=latitude,...")
    c.add_argument("--time-unit", default="s", help="s, ms, us or ns (default s)")
    c.add_argument("--gyro-unit", default="rad/s",
                   help="rad/s or deg/s (rates), rad or deg (increments); default rad/s")
    c.add_argument("--accel-unit", default="m/s2",
                   help="m/s2 or g (specific force), m/s (increments); default m/s2")
    c.add_argument("--angle-unit", default="deg", help="lat/lon/roll/pitch/yaw: deg or rad")
    c.add_argument("--mems-axes", default="x,y,z",
                   help="FRD x,y,z in the file's sensor axes, e.g. x,-y,-z for FLU data")
    p.set_defaults(func=run)


def _inputs(args, low: int, high: int, names: str) -> list[str]:
    if not low <= len(args.inputs) <= high:
        raise MemscalError(f"import {args.format} takes {names}; got {len(args.inputs)} "
                           "input file(s)")
    return args.inputs


def _read_ros2(args, progress) -> dict:
    from memscal.importers.ros2 import Ros2Topics, import_ros2
    (bag,) = _inputs(args, 1, 1, "one BAG.mcap")
    if not args.mems_topic:
        raise MemscalError("import ros2 needs --mems-topic (see --list-topics)")
    topics = Ros2Topics(args.mems_topic, args.reference_fix_topic, args.reference_attitude_topic,
                        args.reference_imu_topic, args.gnss_topic, args.mems_frame,
                        args.time_source, args.gnss_velocity_topic)
    parts = import_ros2(bag, topics, args.mems_rate_hz, args.reference_imu_rate_hz, progress)
    if parts["reference"] is None and parts["gnss"] is None:
        raise MemscalError("import ros2 needs something to calibrate against: a reference "
                           "(--reference-fix-topic and --reference-attitude-topic) or GNSS "
                           "fixes (--gnss-topic)")
    return {**parts, "time_base": args.time_base or "unix", "source": f"ros2 bag {bag}"}


def _read_i2nav(args, progress) -> dict:
    from memscal.importers import i2nav
    files = _inputs(args, 1, 3, "IMU.txt [NAV.nav [GNSS.pos]] (or --nav, --gnss)")
    nav = args.nav or (files[1] if len(files) >= 2 else None)
    gnss_file = args.gnss or (files[2] if len(files) == 3 else None)
    if (args.nav and len(files) >= 2) or (args.gnss and len(files) == 3):
        raise MemscalError("import i2nav: give the .nav and GNSS files either as inputs or "
                           "with --nav/--gnss, not both")
    if nav is None and gnss_file is None:
        raise MemscalError("import i2nav needs something to calibrate against: a reference "
                           "NAV.nav (--nav) or GNSS fixes (--gnss GNSS.pos), or both")
    progress("read IMU", 0.0)
    mems = i2nav.read_imu(files[0])
    reference, week = None, None
    if nav is not None:
        progress("read .nav", 0.6)
        reference, week = i2nav.read_nav(nav)
    gnss = i2nav.read_gnss(gnss_file) if gnss_file is not None else None
    progress("read", 1.0)
    used = [files[0], *(f for f in (nav, gnss_file) if f is not None)]
    return {"mems": mems, "reference": reference, "reference_imu": None, "gnss": gnss,
            "time_base": args.time_base or "gps", "source": f"i2nav {' '.join(used)}",
            "extra": {} if week is None else {"gps_week": week}}


def _read_csv(args, progress) -> dict:
    from memscal.importers import csv_import as C
    files = _inputs(args, 1, 2, "MEMS.csv [REFERENCE.csv]")
    units = C.CsvUnits(args.time_unit, args.gyro_unit, args.accel_unit, args.angle_unit,
                       args.mems_axes)
    progress("read MEMS", 0.0)
    mems, gnss = C.read_mems_gnss_csv(files[0], C.parse_mapping(args.mems_columns), units)
    ref = None
    if len(files) == 2:
        progress("read reference", 0.7)
        ref = C.read_reference_csv(files[1], C.parse_mapping(args.reference_columns), units)
    elif gnss is None:
        raise MemscalError(f"import csv needs something to calibrate against: a "
                           f"REFERENCE.csv, or GNSS columns ({', '.join(C.GNSS_FIELDS[:3])}) "
                           f"in {files[0]}")
    progress("read", 1.0)
    return {"mems": mems, "reference": ref, "reference_imu": None, "gnss": gnss,
            "time_base": args.time_base or "gps", "source": f"csv {' '.join(files)}"}


def run(args) -> int:
    if args.format == "ros2" and args.list_topics:
        from memscal.importers.ros2 import list_topics
        (bag,) = _inputs(args, 1, 1, "one BAG.mcap")
        for topic, (schema, count) in sorted(list_topics(bag).items()):
            print(f"{topic:<40} {schema:<36} {count:>9} messages")
        return 0
    if not args.out:
        raise MemscalError("import needs --out LOG.mcap")
    from memscal.cli.inspect_cmd import format_report
    from memscal.importers.assemble import assemble_log
    from memscal.io.validate import analyze_file
    from memscal.io.writer import write_log

    progress = Progress(f"import {args.format}", enabled=not args.quiet)
    reader = {"ros2": _read_ros2, "i2nav": _read_i2nav, "csv": _read_csv}[args.format]
    parts = reader(args, progress)
    log = assemble_log(parts["mems"], parts["reference"], parts["reference_imu"],
                       parts["gnss"], time_base=parts["time_base"], source=parts["source"],
                       mems_rate_hz=args.mems_rate_hz, reference_rate_hz=args.reference_rate_hz,
                       reference_imu_rate_hz=args.reference_imu_rate_hz,
                       extra=parts.get("extra"), **metadata_kwargs(args))
    if args.estimate_offset:
        if log.reference_imu is None:
            raise MemscalError("--estimate-offset needs a reference IMU (--reference-imu-topic)")
        from memscal.capture.alignment import estimate_log_offset
        est = estimate_log_offset(log.mems, log.metadata.mems_rate_hz, log.reference_imu,
                                  log.metadata.reference_imu_rate_hz)
        log.metadata.mems_time_offset_s = est.offset_s
        log.metadata.extra["time_alignment"] = est.to_dict()
    progress("write", 0.0)
    write_log(args.out, log)
    progress("write", 1.0)
    report = analyze_file(args.out)
    if not args.quiet or report.exit_code:
        print(format_report(report))
    print(f"memscal import: wrote {args.out}: {len(log.mems)} MEMS samples, "
          + (f"{len(log.reference)} reference solutions" if log.reference is not None
             else f"{len(log.gnss)} GNSS fixes (no reference INS)")
          + (f", MEMS time offset {log.metadata.mems_time_offset_s * 1e3:.3f} ms"
             if log.metadata.mems_time_offset_s is not None else ""))
    fatal = [f for f in report.findings if f.severity == "fatal"]
    if fatal:
        raise MemscalError(f"{args.out} is not a usable calibration log: {fatal[0].message}")
    return report.exit_code
