"""``memscal inspect LOG.mcap [--json]``: what a calibration log holds and what is wrong with it.

Prints the file's metadata, its channels (topic, schema, messages, samples, measured vs
declared rate, duration, first/last time), the time gaps and the validation findings of
memscal.io.validate. Exit status: 0 without fatal or error findings, 1 with errors, 2 with a
fatal finding (unreadable file, missing MEMS channel, neither a reference nor GNSS fixes,
no time overlap).

Public names: register(subparsers), run(args) -> int, format_report(LogReport) -> str
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

from memscal.io.validate import LogReport, analyze_file

DESCRIPTION = """\
Check a calibration log (one MCAP file, docs/log-format.md) before calibrating with it.
Shows the metadata (unit, IMU model, declared rates, lever arm, mounting, factory
coefficients), every channel with its message and sample counts, measured and declared rate
and time range, the gaps in time, and the defects found: missing channels, time going
backwards or repeated, NaN/inf, rates off the declared ones, deg/s or g where rad/s and m/s^2
are declared, non-unit quaternions, latitude/longitude out of range, MEMS and reference times
that do not overlap. Exit status 0: usable; 1: errors; 2: fatal (not usable or not readable).
"""


REFERENCE_KINDS = {
    "ins": "ins: a reference navigation solution (/reference/nav)",
    "gnss": "gnss: GNSS fixes alone (/gnss/fix: position, velocity if given; no attitude)",
    "none": "none: nothing to calibrate against",
}


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "inspect", help="show the channels, metadata and defects of a calibration log",
        description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("log", metavar="LOG.mcap", help="calibration log to inspect")
    parser.add_argument("--json", action="store_true",
                        help="print one machine-readable JSON document instead of text")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    report = analyze_file(args.log)
    text = json.dumps(report.to_dict(), indent=2, allow_nan=False) if args.json \
        else format_report(report)
    try:
        print(text, flush=True)
    except BrokenPipeError:  # `memscal inspect LOG | head`: not an error of the log
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    fatal = [f for f in report.findings if f.severity == "fatal"]
    if fatal:
        print(f"memscal inspect: error: {fatal[0].message}", file=sys.stderr)
    return report.exit_code


def _num(x: float | None, fmt: str = ".3f") -> str:
    return "-" if x is None or not math.isfinite(x) else format(x, fmt)


def _vec(v, scale: float = 1.0, fmt: str = ".3f") -> str:
    return "[" + ", ".join(format(x * scale, fmt) for x in v) + "]"


def _metadata_lines(report: LogReport) -> list[str]:
    m = report.metadata
    if m is None:
        return []
    coeffs = "none (raw data)" if m.factory_coefficients is None else \
        "applied by the unit (" + ", ".join(map(str, m.factory_coefficients)) + ")"
    rates = ", ".join(f"{name} " + ("-" if r is None else f"{r:g} Hz") for name, r in (
        ("MEMS", m.mems_rate_hz), ("reference", m.reference_rate_hz),
        ("reference IMU", m.reference_imu_rate_hz), ("GNSS", m.gnss_rate_hz)))
    lines = [
        f"unit       {m.unit_serial}   IMU model {m.imu_model}   time base {m.time_base}"
        + (f"   source {m.source}" if m.source else ""),
        f"rates      {rates}",
        f"frames     body {m.body_frame}, nav {m.nav_frame}; lever arm {_vec(m.lever_arm_m)} m;"
        f" mounting roll/pitch/yaw {_vec(m.mounting_rpy_rad, 180 / math.pi, '.2f')} deg",
        f"factory coefficients: {coeffs}",
        f"stationary until: {_num(m.stationary_end_s)} s",
    ]
    if m.mems_time_offset_s is not None:
        lines.append(f"MEMS time offset {m.mems_time_offset_s * 1e3:+.3f} ms to the reference's "
                     "clock (applied by calibrate, ekf, compare and navigate)")
    if m.extra:
        lines.append(f"extra      {json.dumps(m.extra, default=str)[:200]}")
    return lines


def format_report(report: LogReport) -> str:
    """The human-readable inspect output."""
    size = "" if report.file_size is None else f"{report.file_size / 1e6:.1f} MB, "
    state = {True: "complete", False: "NOT CLOSED (no summary/footer)", None: "unreadable"}
    out = [f"log        {report.path}  ({size}{report.format or 'unknown format'}, "
           f"{state[report.complete]})"]
    out += _metadata_lines(report)
    if report.metadata is not None:
        out += _channel_lines(report)
        out += ["", "reference  " + REFERENCE_KINDS[report.reference_kind]]
    counts = ", ".join(f"{report.count(s)} {s}" for s in ("fatal", "error", "warning", "info"))
    out += ["", f"findings   {counts}"]
    out += [f"  {f.severity:<8} {f.message}" for f in report.findings]
    verdict = {0: "usable", 1: "errors: fix the log before calibrating",
               2: "fatal: the log cannot be used"}[report.exit_code]
    out += ["", f"result     {verdict} (exit {report.exit_code})"]
    return "\n".join(out)


def _channel_lines(report: LogReport) -> list[str]:
    out = ["", "channels"]
    head = (f"  {'topic':<18} {'schema':<36} {'messages':>8} {'samples':>9} "
            f"{'rate Hz meas/decl':>19} {'duration s':>11} {'first s':>16} {'last s':>16}")
    out.append(head)
    for c in report.channels:
        rate = f"{_num(c.measured_rate_hz, '.2f')} / {_num(c.declared_rate_hz, '.2f')}"
        samples = "-" if c.samples is None else str(c.samples)
        out.append(f"  {c.topic:<18} {c.schema:<36} {c.messages:>8} {samples:>9} {rate:>19} "
                   f"{_num(c.duration_s):>11} {_num(c.first_time_s):>16} "
                   f"{_num(c.last_time_s):>16}")
    if not report.channels:
        out.append("  (none)")
    out += ["", "gaps"]
    gaps = [c for c in report.channels if c.gap_count]
    for c in gaps:
        shown = ", ".join(f"{g.length_s:.3f} s after {g.start_s:.3f} s" for g in c.gaps)
        more = " ..." if c.gap_count > len(c.gaps) else ""
        out.append(f"  {c.topic}: {c.gap_count} gaps; {shown}{more}")
    if not gaps:
        out.append("  (none)")
    return out
