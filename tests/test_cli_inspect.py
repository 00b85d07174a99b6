"""``memscal inspect`` run as a user runs it: a subprocess, exit codes, no tracebacks."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from io_helpers import make_log
from memscal.io.writer import LogWriter, write_log

SRC = Path(__file__).resolve().parents[1] / "src"


def _command() -> list[str]:
    return [sys.executable, "-m", "memscal", "inspect"]


def inspect(*args) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(SRC))
    proc = subprocess.run([*_command(), *map(str, args)], capture_output=True, text=True,
                          env=env, timeout=60)
    assert "Traceback" not in proc.stderr, proc.stderr
    return proc


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("inspect")
    good = make_log(30.0, seed=30)
    write_log(d / "good.mcap", good)
    bad = make_log(30.0, seed=31)
    bad.mems.time_s[1500] -= 0.1
    bad.mems.dvel_m_s[2000, 0] = math.nan
    write_log(d / "bad.mcap", bad)
    with LogWriter(d / "no_ref.mcap", good.metadata) as w:
        w.write_mems(good.mems)
    (d / "notes.mcap").write_text("not a log\n")
    return d


def test_good_log_exits_0_and_shows_channels_and_metadata(logs):
    proc = inspect(logs / "good.mcap")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    assert proc.stderr == ""
    for text in ("memscal.log/1", "GKV10-0042", "GKV-10", "/mems/imu", "/reference/nav",
                 "/reference/imu", "/gnss/fix", "memscal_msgs/msg/ImuIncrementBatch",
                 "200.00 / 200.00", "5.00 / 5.00", "6000", "usable (exit 0)", "gaps\n  (none)"):
        assert text in out, text


def test_errors_exit_1_and_name_channel_field_time(logs):
    proc = inspect(logs / "bad.mcap")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "/mems/imu time_s t=7.405 s: time goes backwards 1 times" in proc.stdout
    assert "/mems/imu dvel_m_s t=10.005 s: 1 samples with NaN or inf" in proc.stdout
    assert "gaps longer than 2.5 nominal periods" in proc.stdout


@pytest.mark.parametrize("name, words", [
    ("no_ref.mcap", "no reference to calibrate against"),
    ("notes.mcap", "notes.mcap: not an MCAP file"),
    ("missing.mcap", "missing.mcap: log file not found"),
])
def test_fatal_exits_2_with_one_clear_error_line(logs, name, words):
    proc = inspect(logs / name)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert proc.stderr.startswith("memscal inspect: error: ") and words in proc.stderr
    assert proc.stderr.count("\n") == 1
    assert words in proc.stdout and "fatal" in proc.stdout


def test_json_document(logs):
    proc = inspect(logs / "bad.mcap", "--json")
    assert proc.returncode == 1
    doc = json.loads(proc.stdout)
    assert doc["exit_code"] == 1 and doc["counts"]["error"] == 2 and doc["complete"] is True
    channels = {c["topic"]: c for c in doc["channels"]}
    assert channels["/mems/imu"]["samples"] == 6000
    assert channels["/mems/imu"]["declared_rate_hz"] == 200.0
    assert channels["/mems/imu"]["gap_count"] == 1
    assert doc["metadata"]["lever_arm_m"] == [0.12, -0.034, 0.25]
    errors = [f for f in doc["findings"] if f["severity"] == "error"]
    assert {(f["channel"], f["field"]) for f in errors} == {("/mems/imu", "time_s"),
                                                           ("/mems/imu", "dvel_m_s")}
    fatal = json.loads(inspect(logs / "missing.mcap", "--json").stdout)
    assert fatal["exit_code"] == 2 and fatal["findings"][0]["severity"] == "fatal"


def test_help_describes_the_command():
    proc = inspect("--help")
    assert proc.returncode == 0
    assert "Check a calibration log" in proc.stdout and "--json" in proc.stdout
