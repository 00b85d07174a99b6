"""Plots (PNG) and a self-contained HTML report of a comparison document
(memscal.compare, docs/compare.md). Everything is drawn from the document alone, so a saved
COMPARE.json can be rendered again later.

- ``plot_estimates``: estimate histories with 3-sigma bands of the filter (every update) and
  the smoother (while streaming), the user's series if any, the final values and the
  truth, for the gyro and accelerometer biases and six K terms;
- ``plot_ds``: free-inertial dS(t) of every coefficient set on one log-scale axis (the
  paper's figures 4-6 in one picture);
- ``plot_sigmas``: per coefficient, the smoother − filter difference in combined sigmas,
  the errors in own sigmas (with a truth) and the sigma ratio smoother / filter;
- ``write_html``: the three PNGs (written next to the HTML and embedded as base64), tables
  per coefficient, per group, dS, run times, the smoother's observability and the filter's
  gating. No network access is needed to view it.

Units: the document is SI; plots and tables show deg/h, mg and ppm, dS in km.

Public names: PANELS, plot_estimates, plot_ds, plot_sigmas, write_html.
"""

from __future__ import annotations

import base64
import html
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from memscal.coefficients import COEFFICIENT_NAMES
from memscal.compare.estimate import GROUPS, group_of
from memscal.compare.text import display_name
from memscal.jsonfile import to_json_types, write_text_atomic
from memscal.units import DEG_H

#: Coefficients drawn by plot_estimates: the biases, the yaw-rate column of Kg (observable
#: on a car drive) and the diagonal of Ka.
PANELS = (0, 1, 2, 3, 4, 5, 8, 11, 14, 15, 19, 23)

_COLORS = {"as_logged": "0.45", "factory": "tab:brown", "filter": "tab:blue",
           "smoother": "tab:orange", "truth": "black", "user": "tab:green"}
_LABELS = {"filter": "filter (EKF)", "smoother": "smoother (graph)", "user": "user / on-board",
           "truth": "truth", "as_logged": "as logged", "factory": "factory"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _arr(x) -> np.ndarray:
    """JSON list (None = missing) -> float array with NaN."""
    return np.array(to_json_types(x), dtype=float)


def _labels(doc) -> list[str]:
    return [k for k in ("filter", "smoother", "user") if k in doc["estimators"]]


def plot_estimates(doc: dict[str, Any], out: str | os.PathLike) -> None:
    """Estimate histories with 3-sigma bands (see module docstring)."""
    doc = to_json_types(doc)
    plt = _plt()
    fig, axes = plt.subplots(4, 3, figsize=(15, 13))
    hist = doc.get("histories", {})
    rows = doc["coefficients"]
    t_end = doc["log"]["end_s"]
    t_off = 0.012 * (t_end - doc["log"]["start_s"]) / 60.0
    for ax, j in zip(axes.ravel(), PANELS, strict=True):
        g = group_of(j)
        sc = g.display_scale
        lims = []
        for n_est, k in enumerate(_labels(doc)):
            color = _COLORS[k]
            h = hist.get(k)
            if h and h["time_s"]:
                t = _arr(h["time_s"]) / 60.0
                v = np.array(h["value"], dtype=float)[:, j] / sc
                s = np.array(h["sigma"], dtype=float)[:, j] / sc
                style = "o-" if t.size < 60 else "-"
                ax.plot(t, v, style, color=color, lw=1.2, ms=3, label=_LABELS[k])
                if np.isfinite(s).any():
                    ax.fill_between(t, v - 3 * s, v + 3 * s, color=color, alpha=0.15, lw=0)
                half = t >= t[0] + 0.5 * (t[-1] - t[0])
                lims.extend(v[half & np.isfinite(v)].tolist())
            val, sig = rows[j][k]["value"], rows[j][k]["sigma"]
            if val is not None:
                yerr = None if sig is None else [[3 * sig / sc]]
                ax.errorbar([t_end / 60.0 + (n_est - 1) * t_off], [val / sc], yerr=yerr,
                            fmt="s", color=color, ms=5, capsize=3,
                            label=None if h else _LABELS[k] + " (final)")
                lims.append(val / sc)
                if sig is not None:
                    lims.extend([val / sc - 4 * sig / sc, val / sc + 4 * sig / sc])
        tr = rows[j].get("truth")
        if tr is not None:
            ax.axhline(tr / sc, color="black", ls="--", lw=1.0, label="truth")
            lims.append(tr / sc)
        if lims:
            lo, hi = float(np.nanmin(lims)), float(np.nanmax(lims))
            pad = 0.15 * (hi - lo) if hi > lo else max(abs(hi), 1e-9) * 0.5
            ax.set_ylim(lo - pad, hi + pad)
        ax.set_title(f"{display_name(COEFFICIENT_NAMES[j])} ({COEFFICIENT_NAMES[j]})",
                     fontsize=9)
        ax.set_ylabel(g.display_unit)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("log time, min")
    axes[0, 0].legend(fontsize=7, loc="best")
    fig.suptitle("Estimates with 3-sigma bands: filter at every update, smoother while "
                 "streaming; squares: final estimates ± 3σ at the end of the log; "
                 "dashed: truth", fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    fig.savefig(out, dpi=90)
    plt.close(fig)


def plot_ds(doc: dict[str, Any], out: str | os.PathLike) -> None:
    """dS(t) of every coefficient set on one log-scale axis."""
    doc = to_json_types(doc)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(10, 5.5))
    for k, d in doc["free_inertial"]["sets"].items():
        t = _arr(d["curve"]["time_since_start_s"]) / 60.0
        ds = _arr(d["curve"]["ds_m"]) / 1e3
        ok = ds > 0
        ax.plot(t[ok], ds[ok], color=_COLORS.get(k, None),
                ls="--" if k == "truth" else "-", lw=1.5,
                label=f"{_LABELS.get(k, k)}: max {d['max_ds_m'] / 1e3:.3g} km")
    ax.set_yscale("log")
    ax.set_xlabel("time since start of free-inertial navigation, min")
    ax.set_ylabel("dS, km (log scale)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title("Free-inertial circular error dS with each coefficient set applied "
                 f"(from t = {doc['free_inertial']['start_s']:.0f} s)", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def plot_sigmas(doc: dict[str, Any], out: str | os.PathLike) -> None:
    """Per coefficient: differences and errors in sigmas, sigma ratio smoother / filter."""
    doc = to_json_types(doc)
    plt = _plt()
    rows = doc["coefficients"]
    x = np.arange(len(rows))
    has_truth = any(r.get("truth") is not None for r in rows)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(14, 8), sharex=True)
    series = [("smoother − filter", "tab:purple",
               [r["differences"].get("smoother_minus_filter", {}).get("in_sigmas")
                for r in rows])]
    if "user" in doc["estimators"]:
        series.append(("user − smoother", "tab:olive",
                       [r["differences"]["user_minus_smoother"]["in_sigmas"] for r in rows]))
    if has_truth:
        for k in _labels(doc):
            series.append((f"{_LABELS[k]} − truth, own σ", _COLORS[k],
                           [r["errors"][k]["in_own_sigmas"] for r in rows]))
    w = 0.8 / len(series)
    for n, (label, color, vals) in enumerate(series):
        a1.bar(x - 0.4 + w * (n + 0.5), _arr(vals), width=w, color=color, label=label)
    for y in (-3, 3):
        a1.axhline(y, color="red", ls=":", lw=1)
    a1.axhline(0, color="black", lw=0.6)
    a1.set_ylabel("sigmas")
    a1.set_title("Differences (combined sigmas) and errors against truth (own sigmas); "
                 "dotted: ±3", fontsize=10)
    a1.legend(fontsize=8, ncol=3)
    a1.grid(axis="y", alpha=0.3)
    sf = _arr([r["filter"]["sigma"] for r in rows])
    ss = _arr([r["smoother"]["sigma"] for r in rows])
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = ss / sf
    ratio = np.where(np.isfinite(ratio) & (ratio > 0), ratio, np.nan)
    a2.bar(x, ratio - 1.0, bottom=1.0, color=np.where(ratio <= 1.0, "tab:green", "tab:red"))
    a2.axhline(1.0, color="black", lw=0.8)
    a2.set_yscale("log")
    span = np.nanmax(np.abs(np.log10(ratio))) if np.isfinite(ratio).any() else 0.0
    span = max(1.15 * span, 0.02)
    a2.set_ylim(10 ** -span, 10 ** span)
    a2.set_ylabel("σ smoother / σ filter")
    a2.set_title("Sigma ratio per coefficient (< 1: the smoother claims more certainty)",
                 fontsize=10)
    a2.grid(axis="y", which="both", alpha=0.3)
    a2.set_xticks(x)
    a2.set_xticklabels([display_name(r["name"]) for r in rows], rotation=60, fontsize=8)
    for g in GROUPS[1:]:
        for a in (a1, a2):
            a.axvline(g.index.start - 0.5, color="0.6", lw=0.8)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)


# ------------------------------------------------------------------------------- HTML
def _f(x, scale: float = 1.0, spec: str = ".4g") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return format(x / scale, spec)


def _table(header: list[str], body: list[list[str]], cls: str = "") -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in header)
    rows = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in body)
    return f'<table class="{cls}"><thead><tr>{h}</tr></thead><tbody>{rows}</tbody></table>'


def _flag(z, limit: float = 3.0) -> str:
    s = _f(z, 1.0, "+.2f")
    if z is not None and math.isfinite(z) and abs(z) > limit:
        return f'<span class="bad">{s}</span>'
    return s


def _coefficient_tables(doc) -> str:
    rows = doc["coefficients"]
    labels = _labels(doc)
    has_truth = any(r.get("truth") is not None for r in rows)
    out = []
    for g in GROUPS:
        sc = g.display_scale
        spec = ".4f" if g.name.endswith("bias") else ".2f"
        header = ["coefficient"] + [f"{_LABELS[k]} [{g.display_unit}]" for k in labels]
        header += ["smoother − filter [σ]"]
        if "user" in labels:
            header += ["user − smoother [σ]", "user − filter [σ]"]
        if has_truth:
            header += [f"truth [{g.display_unit}]"]
            header += [f"{_LABELS[k]} error [{g.display_unit}] / [own σ]" for k in labels]
        body = []
        for r in rows[g.index]:
            line = [f"<code>{html.escape(r['name'])}</code>"]
            for k in labels:
                line.append(f"{_f(r[k]['value'], sc, '+' + spec)} ± {_f(r[k]['sigma'], sc, spec)}")
            d = r["differences"]
            line.append(_flag(d.get("smoother_minus_filter", {}).get("in_sigmas")))
            if "user" in labels:
                line += [_flag(d["user_minus_smoother"]["in_sigmas"]),
                         _flag(d["user_minus_filter"]["in_sigmas"])]
            if has_truth:
                line.append(_f(r["truth"], sc, "+" + spec))
                for k in labels:
                    e = r["errors"][k]
                    line.append(f"{_f(e['value'], sc, '+' + spec)} / "
                                f"{_flag(e['in_own_sigmas'])}")
            body.append(line)
        out.append(f"<h3>{html.escape(g.title)} — unit {html.escape(g.display_unit)} "
                   f"(JSON: {html.escape(g.unit)})</h3>" + _table(header, body))
    return "\n".join(out)


def _group_table(doc) -> str:
    labels = _labels(doc)
    has_truth = any(r.get("truth") is not None for r in doc["coefficients"])
    header = ["group", "unit", "estimate", "given", "RMS σ"]
    if has_truth:
        header += ["RMS error", "max |error|", "RMS error [own σ]", "max |error| [own σ]",
                   "within 3σ", "NEES (dof)"]
    body = []
    for g in GROUPS:
        s = doc["groups"][g.name]
        for n, k in enumerate(labels):
            e = s["estimates"][k]
            line = [html.escape(g.title) if n == 0 else "", g.display_unit if n == 0 else "",
                    _LABELS[k], f"{e['provided']}/{s['count']}",
                    _f(e["rms_sigma"], g.display_scale)]
            if has_truth:
                line += [_f(e["rms_error"], g.display_scale),
                         _f(e["max_abs_error"], g.display_scale),
                         _f(e["rms_error_in_own_sigmas"], 1, ".2f"),
                         _flag(e["max_abs_error_in_own_sigmas"]).replace("+", ""),
                         f"{e['within_3_sigma']}/{e['provided']}",
                         f"{_f(e['nees'], 1, '.1f')} ({e['nees_dof']})"]
            body.append(line)
    out = _table(header, body)
    header = ["group", "pair", "RMS difference [σ]", "max |difference| [σ]"]
    if has_truth:
        header += ["smoother / filter RMS error"]
    header += ["smoother / filter RMS σ"]
    body = []
    for g in GROUPS:
        s = doc["groups"][g.name]
        for n, (key, d) in enumerate(s["differences"].items()):
            line = [html.escape(g.title) if n == 0 else "", key.replace("_minus_", " − "),
                    _f(d["rms_in_sigmas"], 1, ".2f"), _flag(d["max_abs_in_sigmas"])]
            ratio = s.get("smoother_over_filter", {})
            if n == 0:
                if has_truth:
                    r = ratio.get("rms_error")
                    txt = _f(r, 1, ".3f")
                    line.append(f'<span class="bad">{txt}</span>' if r is not None and r > 1
                                else txt)
                line.append(_f(ratio.get("rms_sigma"), 1, ".3f"))
            else:
                line += [""] * (2 if has_truth else 1)
            body.append(line)
    return out + "<p>Differences between the estimates, in combined sigmas, and the ratios "\
        "smoother / filter (&lt; 1: the smoother is closer to the truth, or more certain).</p>"\
        + _table(header, body)


def _ds_table(doc) -> str:
    body = []
    for k, d in doc["free_inertial"]["sets"].items():
        body.append([html.escape(_LABELS.get(k, k)), html.escape(d["description"]),
                     _f(d["final_ds_m"], 1e3, ".3f"), _f(d["max_ds_m"], 1e3, ".3f"),
                     _f(d["equivalent_gyro_drift_rad_s"], DEG_H, ".4f"),
                     _f(d["as_logged_over_this_max_ds"], 1, ".1f")])
    return _table(["set", "coefficients applied", "final dS [km]", "max dS [km]",
                   "equivalent gyro drift [deg/h]", "as logged / this (max dS)"], body)


def _observability_table(doc) -> str:
    obs = (doc.get("smoother") or {}).get("observability") or {}
    ratio = obs.get("posterior_over_prior_sigma") or {}
    if not ratio:
        return "<p>not available</p>"
    body = []
    for name in COEFFICIENT_NAMES:
        r = ratio.get(name)
        txt = _f(r, 1, ".3f")
        if r is not None and r > 0.5:
            txt = f'<span class="bad">{txt}</span>'
        body.append([f"<code>{html.escape(name)}</code>", txt])
    weak = ", ".join(obs.get("poorly_determined") or []) or "none"
    return (f"<p>posterior σ / prior σ of the smoother (≈ 1: not determined by the drive; "
            f"≪ 1: well determined). Poorly determined (&gt; 0.5): "
            f"{html.escape(weak)}.</p>" + _table(["coefficient", "posterior / prior σ"], body,
                                                "narrow"))


def _gating_table(doc) -> str:
    f = doc.get("filter") or {}
    gating = f.get("gating") or {}
    body = []
    for k, v in gating.items():
        first = ", ".join(f"{t:.1f}" for t in (v.get("first_rejections_s") or [])[:5])
        body.append([html.escape(k), "yes" if v.get("used") else "no",
                     str(v.get("accepted")), str(v.get("rejected")),
                     _f(v.get("mean_nis"), 1, ".3f"), str(v.get("skipped_mems_gap")),
                     str(v.get("skipped_reference_gap")), first or "–"])
    return (f"<p>gate {_f(f.get('gate_sigma'), 1, 'g')} σ; {f.get('update_epochs')} update "
            f"epochs; reference increments: {html.escape(str(f.get('reference_increments')))}"
            f"; prior: {html.escape(str(f.get('prior_source')))}</p>"
            + _table(["observation", "used", "accepted", "rejected", "mean NIS",
                      "skipped (MEMS gap)", "skipped (reference gap)",
                      "first rejections [s]"], body, "narrow"))


_CSS = """
body { font-family: sans-serif; margin: 1.5em; color: #222; max-width: 1500px; }
table { border-collapse: collapse; margin: 0.5em 0 1.2em 0; font-size: 0.85em; }
th, td { border: 1px solid #bbb; padding: 3px 7px; text-align: right; }
th { background: #eee; } td:first-child, th:first-child { text-align: left; }
table.narrow td { min-width: 5em; }
.bad { color: #b00; font-weight: bold; }
img { max-width: 100%; border: 1px solid #ddd; margin: 0.5em 0; }
code { font-size: 0.95em; }
"""


def write_html(doc: dict[str, Any], out: str | os.PathLike,
               title: str | None = None) -> dict[str, Any]:
    """Write the PNGs next to ``out`` (``<stem>_estimates.png``, ``<stem>_ds.png``,
    ``<stem>_sigmas.png``) and the self-contained HTML report; returns the paths."""
    doc = to_json_types(doc)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    pngs = {"estimates": out.with_name(f"{out.stem}_estimates.png"),
            "ds": out.with_name(f"{out.stem}_ds.png"),
            "sigmas": out.with_name(f"{out.stem}_sigmas.png")}
    plot_estimates(doc, pngs["estimates"])
    plot_ds(doc, pngs["ds"])
    plot_sigmas(doc, pngs["sigmas"])
    img = {k: base64.b64encode(p.read_bytes()).decode("ascii") for k, p in pngs.items()}
    lg = doc["log"]
    rt = doc["run_times_s"]
    xr = doc.get("x_realtime") or {}
    title = title or f"memscal compare: {lg['unit_serial']} ({lg['imu_model']})"
    inputs = doc.get("inputs") or {}
    user = doc["estimators"].get("user")
    user_html = ""
    if user:
        fields = ", ".join(user.get("fields") or []) or "all 24 (coefficients file)"
        user_html = (f"<p>User estimates: <code>{html.escape(str(user.get('file', '')))}</code>"
                     f" ({html.escape(str(user.get('format')))}, {user.get('epochs')} epoch(s)"
                     f"; fields: {html.escape(fields)}). The last epoch is the final "
                     "estimate.</p>")
    parts = [
        f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>",
        f"<h1>{html.escape(title)}</h1>",
        f"<p>Log <code>{html.escape(str(lg['path']))}</code>: {lg['span_s']:.0f} s, "
        f"stationary part until {_f(lg.get('stationary_end_s'), 1, '.1f')} s, data "
        f"{html.escape(lg['data'])}, reference IMU: {'yes' if lg['reference_imu'] else 'no'}."
        f" Truth: {html.escape(str(inputs.get('truth') or 'none'))}; factory file: "
        f"{html.escape(str(inputs.get('factory') or 'none'))}. "
        f"Created {html.escape(doc['created_utc'])} by {html.escape(doc['software'])}.</p>",
        "<p>Units: gyro bias in deg/h, accelerometer bias in mg, Kg and Ka in ppm "
        "(1e-6; diagonal = scale-factor error, off-diagonal = misalignment), dS in km. The "
        "JSON document is in SI units (rad/s, m/s², 1, m, s). Values are ± 1σ. "
        "Differences in sigmas are (a − b) / sqrt(σa² + σb²); errors are estimate − truth, "
        "in the estimate's own σ. Red: beyond 3σ (or smoother worse than filter).</p>",
        user_html,
        f"<h2>Run times</h2><p>smoother {rt['smoother']:.2f} s "
        f"({_f(xr.get('smoother'), 1, '.0f')}× real time), filter {rt['filter']:.2f} s "
        f"({_f(xr.get('filter'), 1, '.0f')}× real time), free-inertial runs "
        f"{rt['free_inertial']:.2f} s, total {rt['total']:.2f} s.</p>",
        "<h2>Per group</h2>", _group_table(doc),
        "<h2>Free-inertial proof (circular error dS)</h2>", _ds_table(doc),
        f'<img alt="dS(t)" src="data:image/png;base64,{img["ds"]}">',
        "<h2>Estimate histories</h2>",
        f'<img alt="estimate histories" src="data:image/png;base64,{img["estimates"]}">',
        "<h2>Per coefficient</h2>",
        f'<img alt="differences in sigmas" src="data:image/png;base64,{img["sigmas"]}">',
        _coefficient_tables(doc),
        "<h2>Smoother: observability</h2>", _observability_table(doc),
        "<h2>Filter: gating</h2>", _gating_table(doc),
        "</body></html>",
    ]
    write_text_atomic(out, "\n".join(parts))
    return {"html": str(out), "png": {k: str(p) for k, p in pngs.items()}}
