"""A user's own estimates (an on-board filter's): CSV tables and MCAP JSON messages, read
with errors naming the file, line or message, and field (read_user_estimates).
"""

from __future__ import annotations

import csv
import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from memscal import __version__
from memscal.coefficients import (
    load_coefficients,
)
from memscal.compare.estimate import (
    ESTIMATE_COLUMNS,
    ESTIMATES_JSON_SCHEMA,
    ONBOARD_TOPIC,
    REQUIRED_COLUMNS,
    Estimate,
    EstimateHistory,
    EstimatesError,
    estimate_from_coefficients,
)
from memscal.jsonfile import read_text

_SIGMA_SUFFIX = "_sigma"
_COLUMN_INDEX = {c: i for i, c in enumerate(ESTIMATE_COLUMNS)}


def _field_index(name: str) -> tuple[int, bool] | None:
    """(coefficient index, is_sigma) of a CSV column / JSON field, None if unknown."""
    if name in _COLUMN_INDEX:
        return _COLUMN_INDEX[name], False
    if name.endswith(_SIGMA_SUFFIX) and name[:-len(_SIGMA_SUFFIX)] in _COLUMN_INDEX:
        return _COLUMN_INDEX[name[:-len(_SIGMA_SUFFIX)]], True
    return None


def _check_fields(names: list[str], where: str) -> list[tuple[int, bool] | None]:
    """Map field names to (index, is_sigma); None for time_s. Raises EstimatesError."""
    seen = set()
    out: list[tuple[int, bool] | None] = []
    for name in names:
        if name in seen:
            raise EstimatesError(f"{where}: field '{name}' appears twice")
        seen.add(name)
        if name == "time_s":
            out.append(None)
            continue
        idx = _field_index(name)
        if idx is None:
            raise EstimatesError(
                f"{where}: unknown field '{name}'; known: time_s, "
                f"{', '.join(ESTIMATE_COLUMNS)} and each with '_sigma' appended "
                "(SI units, see docs/compare.md)")
        out.append(idx)
    missing = [c for c in ("time_s", *REQUIRED_COLUMNS) if c not in seen]
    if missing:
        raise EstimatesError(f"{where}: required field(s) missing: {', '.join(missing)}")
    for name in names:
        if name.endswith(_SIGMA_SUFFIX) and name[:-len(_SIGMA_SUFFIX)] not in seen:
            raise EstimatesError(f"{where}: field '{name}' given without its value field "
                                 f"'{name[:-len(_SIGMA_SUFFIX)]}'")
    return out


def _estimate_from_table(times: list[float], table: np.ndarray,
                         fields: list[tuple[int, bool] | None], fmt: str,
                         path: Path, extra: dict) -> Estimate:
    m = len(times)
    value = np.full((m, 24), np.nan)
    sigma = np.full((m, 24), np.nan)
    for col, f in enumerate(fields):
        if f is None:
            continue
        (sigma if f[1] else value)[:, f[0]] = table[:, col]
    hist = EstimateHistory(np.asarray(times, float), value, sigma)
    src = {"kind": "user", "file": str(path), "format": fmt, "epochs": m,
           "first_time_s": float(times[0]), "last_time_s": float(times[-1]),
           "fields": [n for n in ESTIMATE_COLUMNS if np.isfinite(value[-1, _COLUMN_INDEX[n]])],
           "final": "last epoch", **extra}
    return Estimate("user", value[-1].copy(), sigma[-1].copy(), None, hist, src)


def _number(text: str, where: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise EstimatesError(f"{where}: {text.strip()!r} is not a number") from None
    if not math.isfinite(x):
        raise EstimatesError(f"{where}: {text.strip()!r} is not a finite number")
    return x


def read_estimates_csv(path: str | os.PathLike) -> Estimate:
    """Read a CSV time series of estimates (docs/compare.md): a header line naming the
    columns, one row per epoch, last row = final estimate. Lines starting with '#' and blank
    lines are skipped. Errors name the file, line and column."""
    path = Path(path)
    text = read_text(path, "estimates file (CSV)", EstimatesError, encoding="utf-8-sig")
    header: list[str] | None = None
    fields: list[tuple[int, bool] | None] = []
    times: list[float] = []
    rows: list[list[float]] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        cells = next(csv.reader([line]))
        if header is None:
            header = [c.strip() for c in cells]
            fields = _check_fields(header, f"{path}: line {lineno} (header)")
            t_col = header.index("time_s")
            continue
        if len(cells) != len(header):
            raise EstimatesError(f"{path}: line {lineno}: {len(cells)} fields, the header "
                                 f"has {len(header)}")
        vals = [_number(c, f"{path}: line {lineno}, column '{header[k]}'")
                for k, c in enumerate(cells)]
        for k, f in enumerate(fields):
            if f is not None and f[1] and vals[k] < 0:
                raise EstimatesError(f"{path}: line {lineno}, column '{header[k]}': a sigma "
                                     f"must be >= 0, got {vals[k]}")
        t = vals[t_col]
        if times and not t > times[-1]:
            raise EstimatesError(f"{path}: line {lineno}, column 'time_s': {t} does not "
                                 f"increase (previous {times[-1]})")
        times.append(t)
        rows.append(vals)
    if header is None:
        raise EstimatesError(f"{path}: empty file, expected a header line (docs/compare.md)")
    if not rows:
        raise EstimatesError(f"{path}: no data rows after the header")
    return _estimate_from_table(times, np.asarray(rows, float), fields, "csv", path, {})


def write_estimates_mcap(path: str | os.PathLike, time_s, fields: dict[str, Any],
                         topic: str = ONBOARD_TOPIC) -> None:
    """Write estimates as MCAP: one JSON message per epoch on ``topic`` (schema encoding
    jsonschema, ESTIMATES_JSON_SCHEMA). ``fields`` maps field names (ESTIMATE_COLUMNS, with
    or without '_sigma') to arrays of len(time_s). Mainly for tests and as an example."""
    from mcap.writer import Writer

    t = np.asarray(time_s, float)
    cols = {k: np.asarray(v, float).reshape(t.size) for k, v in fields.items()}
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start(profile="", library=f"memscal {__version__}")
        sid = w.register_schema(name="memscal/OnboardEstimate", encoding="jsonschema",
                                data=json.dumps(ESTIMATES_JSON_SCHEMA).encode())
        cid = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        for k in range(t.size):
            msg = {"time_s": float(t[k]), **{n: float(c[k]) for n, c in cols.items()}}
            ns = max(0, round(t[k] * 1e9))
            w.add_message(cid, log_time=ns, publish_time=ns, sequence=k,
                          data=json.dumps(msg).encode())
        w.finish()


def read_estimates_mcap(path: str | os.PathLike, topic: str = ONBOARD_TOPIC) -> Estimate:
    """Read estimates from the JSON channel ``topic`` of an MCAP file (it may be the
    calibration log itself). Every message carries the same fields; the last is final."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    path = Path(path)
    times: list[float] = []
    rows: list[list[float]] = []
    names: list[str] | None = None
    fields: list[tuple[int, bool] | None] = []
    topics: set[str] = set()
    try:
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            for k, (_, channel, message) in enumerate(reader.iter_messages(topics=[topic])):
                where = f"{path}: topic {topic}, message {k + 1} (log time " \
                        f"{message.log_time / 1e9:.3f} s)"
                if channel.message_encoding != "json":
                    raise EstimatesError(f"{path}: topic {topic} has message encoding "
                                         f"{channel.message_encoding!r}, expected 'json'")
                try:
                    msg = json.loads(message.data)
                except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                    raise EstimatesError(f"{where}: not valid JSON ({exc})") from None
                if not isinstance(msg, dict):
                    raise EstimatesError(f"{where}: expected a JSON object")
                if names is None:
                    names = list(msg)
                    fields = _check_fields(names, where)
                elif set(msg) != set(names):
                    diff = sorted(set(msg) ^ set(names))
                    raise EstimatesError(f"{where}: fields differ from the first message's "
                                         f"({', '.join(diff)})")
                vals = []
                for n, f in zip(names, fields, strict=True):
                    x = msg[n]
                    if isinstance(x, bool) or not isinstance(x, int | float) \
                            or not math.isfinite(x):
                        raise EstimatesError(f"{where}, field '{n}': {x!r} is not a finite "
                                             "number")
                    if f is not None and f[1] and x < 0:
                        raise EstimatesError(f"{where}, field '{n}': a sigma must be >= 0")
                    vals.append(float(x))
                t = vals[names.index("time_s")]
                if times and not t > times[-1]:
                    raise EstimatesError(f"{where}, field 'time_s': {t} does not increase")
                times.append(t)
                rows.append(vals)
            if not rows:
                try:
                    summary = reader.get_summary()
                    if summary is not None:
                        topics = {c.topic for c in summary.channels.values()}
                except (McapError, ValueError, OSError):
                    pass
    except OSError as exc:
        raise EstimatesError(f"{path}: cannot read ({exc.strerror})") from None
    except (McapError, ValueError, EOFError) as exc:
        raise EstimatesError(f"{path}: not a readable MCAP file ({exc})") from None
    if not rows:
        raise EstimatesError(f"{path}: no messages on topic {topic}"
                             + (f" (topics: {', '.join(sorted(topics))})" if topics else ""))
    assert names is not None
    return _estimate_from_table(times, np.asarray(rows, float), fields, "mcap", path,
                                {"topic": topic})


def read_user_estimates(path: str | os.PathLike, topic: str = ONBOARD_TOPIC) -> Estimate:
    """The user's own estimates: a coefficients file (JSON, docs/coefficients.md), a CSV
    time series or an MCAP file with a JSON channel (docs/compare.md), told apart by their
    first bytes."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(64)
    except OSError as exc:
        raise EstimatesError(f"{path}: cannot read ({exc.strerror})") from None
    if head.startswith(b"\x89MCAP"):
        return read_estimates_mcap(path, topic)
    if head.lstrip(b"\xef\xbb\xbf \t\r\n").startswith(b"{"):
        c = load_coefficients(path)
        est = estimate_from_coefficients(c, "user", source={
            "kind": c.source_kind, "detail": c.source_detail, "file": str(path),
            "format": "coefficients", "epochs": 1})
        return est
    return read_estimates_csv(path)


# ------------------------------------------------------------------------------- running
