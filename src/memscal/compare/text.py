"""The comparison document as text: the JSON file (compact number lists) and the
printed table (deg/h, mg, ppm).
"""

from __future__ import annotations

import json
import math
import os
import re
from typing import Any

from memscal.compare.estimate import GROUPS
from memscal.jsonfile import to_json_types, write_text_atomic
from memscal.quality import summary_lines
from memscal.units import DEG_H

_NUMBER = r"(?:-?[0-9][0-9.eE+\-]*|null)"
#: A list of numbers as json.dumps(indent=...) writes it: "[", newline, one item per line.
#: (JSON strings cannot hold a raw newline, so this never matches inside a string.)
_NUM_LIST = re.compile(r"\[\n\s*(" + _NUMBER + r"(?:,\n\s*" + _NUMBER + r")*)\n\s*\]")


def document_text(doc: dict[str, Any]) -> str:
    """The document as JSON text: indented, lists of numbers on one line."""
    text = json.dumps(to_json_types(doc), indent=2, allow_nan=False)
    return _NUM_LIST.sub(lambda m: "[" + ", ".join(x.strip() for x in m.group(1).split(","))
                         + "]", text)


def save_document(doc: dict[str, Any], path: str | os.PathLike) -> None:
    """Write the comparison document atomically (temporary file + rename)."""
    write_text_atomic(path, document_text(doc) + "\n")


def _fmt(x, scale: float = 1.0, spec: str = "+.4f") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return format(x / scale, spec)


def display_name(name: str) -> str:
    """'gyro.matrix[0][2]' -> 'Kg[0][2]' etc. (short names of the table)."""
    return (name.replace("gyro.matrix", "Kg").replace("accel.matrix", "Ka")
            .replace("gyro.bias", "bg").replace("accel.bias", "ba"))


def format_table(doc: dict[str, Any]) -> str:
    """A readable text report of a comparison document (display units deg/h, mg, ppm)."""
    doc = to_json_types(doc)
    labels = [k for k in ("filter", "smoother", "user") if k in doc["estimators"]]
    has_truth = any(r.get("truth") is not None for r in doc["coefficients"])
    out = []
    lg = doc["log"]
    out.append(f"comparison of {lg['path'] or 'the log'}: unit {lg['unit_serial']} "
               f"({lg['imu_model']}), {lg['span_s']:.0f} s, data {lg['data']}")
    out.append("values ± 1 sigma; Δ/σ = (smoother − filter) / sqrt(σf² + σs²)"
               + ("; u−s/σ = the same for user − smoother" if "user" in labels else "")
               + ("; err/σ = (estimate − truth) / own sigma" if has_truth else ""))
    hdr = f"{'coefficient':<11} {'unit':<5} " + " ".join(f"{k + ' ± σ':>22}" for k in labels)
    hdr += f" {'Δ/σ':>7}"
    if "user" in labels:
        hdr += f" {'u−s/σ':>7}"
    if has_truth:
        hdr += f" {'truth':>10} " + " ".join(f"{'err/σ ' + k[:4]:>10}" for k in labels)
    out.append(hdr)
    for r in doc["coefficients"]:
        g = next(g for g in GROUPS if g.name == r["group"])
        sc = g.display_scale
        spec = "+.4f" if g.name.endswith("bias") else "+.1f"
        line = f"{display_name(r['name']):<11} {g.display_unit:<5} "
        line += " ".join(f"{_fmt(r[k]['value'], sc, spec):>11} ± "
                         f"{_fmt(r[k]['sigma'], sc, spec[1:]):<8}" for k in labels)
        d = r["differences"].get("smoother_minus_filter", {}).get("in_sigmas")
        line += f" {_fmt(d, 1.0, '+.2f'):>7}"
        if "user" in labels:
            line += f" {_fmt(r['differences']['user_minus_smoother']['in_sigmas'], 1, '+.2f'):>7}"
        if has_truth:
            line += f" {_fmt(r['truth'], sc, spec):>10} " + " ".join(
                f"{_fmt(r['errors'][k]['in_own_sigmas'], 1, '+.2f'):>10}" for k in labels)
        out.append(line)
    out.append("")
    out.append("per group" + (" (RMS error in display units / RMS error in own sigmas)"
                              if has_truth else " (RMS sigma in display units)"))
    for g in GROUPS:
        s = doc["groups"][g.name]
        parts = []
        for k in labels:
            e = s["estimates"][k]
            if has_truth:
                parts.append(f"{k} {_fmt(e['rms_error'], g.display_scale, '.4g')} / "
                             f"{_fmt(e['rms_error_in_own_sigmas'], 1, '.2f')}σ")
            else:
                parts.append(f"{k} σ {_fmt(e['rms_sigma'], g.display_scale, '.4g')}")
        d = s["differences"].get("smoother_minus_filter", {})
        extra = f"; smoother−filter RMS {_fmt(d.get('rms_in_sigmas'), 1, '.2f')}σ"
        ratio = s.get("smoother_over_filter", {})
        if has_truth and ratio:
            extra += f"; smoother/filter RMS error {_fmt(ratio.get('rms_error'), 1, '.3f')}"
        out.append(f"  {g.title:<32} [{g.display_unit}] " + ", ".join(parts) + extra)
    out.append("")
    fi = doc["free_inertial"]
    out.append(f"free-inertial dS from t = {fi['start_s']:.1f} s (end of the stationary part) "
               f"to {fi['end_s']:.1f} s")
    out.append(f"  {'set':<10} {'final dS, km':>13} {'max dS, km':>11} "
               f"{'equiv. drift, deg/h':>20} {'as logged / this':>17}")
    for k, d in fi["sets"].items():
        drift = d["equivalent_gyro_drift_rad_s"]
        out.append(f"  {k:<10} {_fmt(d['final_ds_m'], 1e3, '.3f'):>13} "
                   f"{_fmt(d['max_ds_m'], 1e3, '.3f'):>11} {_fmt(drift, DEG_H, '.4f'):>20} "
                   f"{_fmt(d['as_logged_over_this_max_ds'], 1, '.1f'):>17}")
    rt = doc["run_times_s"]
    out.append("")
    out.append(f"run times: smoother {rt['smoother']:.2f} s, filter {rt['filter']:.2f} s, "
               f"free-inertial {rt['free_inertial']:.2f} s, total {rt['total']:.2f} s")
    weak = (doc.get("smoother", {}).get("observability") or {}).get("poorly_determined")
    if weak:
        out.append(f"smoother: poorly determined (posterior/prior sigma > 0.5): "
                   f"{', '.join(display_name(w) for w in weak)}")
    gating = doc.get("filter", {}).get("gating") or {}
    if gating:
        out.append("filter gating (accepted / rejected scalars): " + ", ".join(
            f"{k} {v['accepted']}/{v['rejected']}" for k, v in gating.items() if v.get("used")))
    for k in ("smoother", "filter"):
        q = doc.get(k, {}).get("quality")
        if q:
            out += [f"{k} {line}" if i == 0 else line
                    for i, line in enumerate(summary_lines(q))]
    return "\n".join(out)
