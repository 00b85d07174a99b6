"""Reading numeric text tables (whitespace or comma separated) with errors that name the
file and line. Shared by the i2Nav and CSV importers.

Public names: read_table, read_table_rows, column_name, write_table, measured_rate_hz
"""

from __future__ import annotations

import os

import numpy as np

from memscal.errors import MemscalError


def read_table(path: str | os.PathLike, min_cols: int, max_cols: int | None = None,
               header: bool = False, what: str = "table") -> tuple[list[str] | None, np.ndarray]:
    """(column names or None, float64 array (N, C)). Comment lines start with '#' or '%';
    with ``header`` the first other line holds the column names."""
    names, table, _ = read_table_rows(path, min_cols, max_cols, header, what)
    return names, table


def read_table_rows(path: str | os.PathLike, min_cols: int, max_cols: int | None = None,
                    header: bool = False, what: str = "table", empty_as_nan: bool = False
                    ) -> tuple[list[str] | None, np.ndarray, np.ndarray]:
    """read_table, also giving the file line of each row (N,); with ``empty_as_nan`` an
    empty field is NaN instead of an error. A value that is not a number names its line
    and column."""
    names = None
    blocks: list[tuple[np.ndarray, np.ndarray]] = []
    rows: list[list[float]] = []
    lines: list[int] = []
    width = None
    sep = None
    try:
        f = open(path, encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise MemscalError(f"{path}: {what} file not found") from None
    except OSError as exc:
        raise MemscalError(f"{path}: cannot read {what}: {exc.strerror}") from None
    with f:
        for lineno, line in enumerate(f, 1):  # streamed; parsed rows kept in float64 blocks
            text = line.strip()
            if not text or text[0] in "#%":
                continue
            if sep is None:
                sep = "," if "," in text else None
            fields = text.split(sep)
            if header and names is None:
                names = [x.strip() for x in fields]
                continue
            try:
                values = [float(x) for x in fields]
            except ValueError:                      # empty fields, or not a number
                values = _parse_fields(path, lineno, fields, names, what, empty_as_nan)
            if width is None:
                if len(values) < min_cols or (max_cols is not None and len(values) > max_cols):
                    want = f"{min_cols}" if max_cols == min_cols else \
                        f"{min_cols} to {max_cols}" if max_cols else f"at least {min_cols}"
                    raise MemscalError(f"{path}, line {lineno}: {len(values)} columns, a "
                                       f"{what} line has {want}")
                width = len(values)
            elif len(values) != width:
                raise MemscalError(f"{path}, line {lineno}: {len(values)} columns where the "
                                   f"lines before have {width}")
            rows.append(values)
            lines.append(lineno)
            if len(rows) == 65536:
                blocks.append((np.array(rows, dtype=np.float64), np.array(lines)))
                rows, lines = [], []
    if rows:
        blocks.append((np.array(rows, dtype=np.float64), np.array(lines)))
    if not blocks:
        raise MemscalError(f"{path}: no data lines ({what})")
    if len(blocks) == 1:
        return names, blocks[0][0], blocks[0][1]
    return (names, np.concatenate([b[0] for b in blocks]),
            np.concatenate([b[1] for b in blocks]))


def column_name(names: list[str] | None, j: int) -> str:
    """How an error names column j (0-based): its header name, else its number."""
    return repr(names[j]) if names is not None and j < len(names) else str(j + 1)


def _parse_fields(path, lineno: int, fields: list[str], names, what: str,
                  empty_as_nan: bool) -> list[float]:
    out = []
    for j, x in enumerate(fields):
        x = x.strip()
        if not x and empty_as_nan:
            out.append(np.nan)
            continue
        try:
            out.append(float(x))
        except ValueError:
            shown = repr(x) if x else "an empty field"
            raise MemscalError(f"{path}, line {lineno}, column {column_name(names, j)}: "
                               f"{shown} is not a number ({what})") from None
    return out


def write_table(path: str | os.PathLike, columns: list[np.ndarray], header: str | None = None,
                sep: str = " ") -> None:
    """Columns (each (N,)) as text with 17 significant digits (float64 round trip)."""
    table = np.column_stack(columns)
    with open(path, "w", encoding="utf-8") as f:
        if header:
            f.write(header + "\n")
        np.savetxt(f, table, fmt="%.17g", delimiter=sep)


def measured_rate_hz(time_s: np.ndarray) -> float:
    """Median sample rate of times (s), rounded to 1e-3 Hz."""
    dt = np.diff(time_s)
    dt = dt[dt > 0]
    if dt.size == 0:
        raise MemscalError("cannot measure a sample rate: fewer than two increasing times")
    return round(1.0 / float(np.median(dt)), 3)
