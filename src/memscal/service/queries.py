"""What the service accepts from a query: its attachment (nonce, signed identity), the
requester and the role a request needs, and the checks of selector parameters and job
options (types, ranges, finite numbers).

Public names: Requester, authorize, query_attachment, nonce_of, int_param, check_options,
INLINE_REQUESTS, CACHED_READS, NEEDS, MAX_LIST_LIMIT.
"""

from __future__ import annotations

import json
import math
from typing import Any

from memscal.errors import MemscalError
from memscal.graph.config import ADAPT_CHOICES
from memscal.service.api import RequestError
from memscal.service.config import ROLES
from memscal.service.worker import SMOOTHER_OPTIONS
from memscal.vehicle import VEHICLES

#: Largest ``limit`` of a listing (jobs, history).
MAX_LIST_LIMIT = 10000


def int_param(params: dict, name: str, default: int | None = None, low: int = 0,
              high: int = 1 << 62) -> int:
    raw = params.get(name)
    if raw is None:
        if default is None:
            raise RequestError(f"selector parameter {name!r} is missing", "bad_selector")
        return default
    try:
        value = int(raw)
    except ValueError:
        raise RequestError(f"selector parameter {name}={raw!r} is not an integer",
                           "bad_selector") from None
    if not low <= value <= high:
        raise RequestError(f"selector parameter {name}={value} must be within {low}.."
                           f"{high}", "bad_selector")
    return value


def check_options(options: Any) -> dict:
    """Job options (docs/api.md, submit): types and ranges, coefficients documents parsed."""
    from memscal.coefficients import CoefficientSet

    if not isinstance(options, dict):
        raise RequestError("submit: 'options' must be a JSON object", "bad_payload")
    known = {*SMOOTHER_OPTIONS, "nhc_point_m", "factory", "truth"}
    unknown = sorted(set(options) - known)
    if unknown:
        raise RequestError(f"submit: unknown option(s) {', '.join(unknown)}; known: "
                           f"{', '.join(sorted(known))}", "bad_payload")
    for name, typ in SMOOTHER_OPTIONS.items():
        if name not in options:
            continue
        v = options[name]
        ok = (isinstance(v, bool) if typ is bool else isinstance(v, str) if typ is str
              else isinstance(v, int | float) and not isinstance(v, bool))
        if ok and typ in (int, float):
            ok = math.isfinite(v) and (typ is float or int(v) == v)
        if not ok:
            raise RequestError(f"submit: option {name} must be a finite {typ.__name__}, got "
                               f"{v!r}", "bad_payload")
    dt = options.get("keyframe_dt_s", 1.0)
    if not 0.05 <= dt <= 60.0:
        raise RequestError(f"submit: option keyframe_dt_s={dt} s is outside 0.05..60 s",
                           "bad_payload")
    if not 1 <= options.get("chunk_keyframes", 1) <= 100000:
        raise RequestError("submit: option chunk_keyframes must be within 1..100000",
                           "bad_payload")
    if options.get("final_solver", "qr") not in ("qr", "lm"):
        raise RequestError("submit: option final_solver must be 'qr' or 'lm'",
                           "bad_payload")
    if options.get("adapt_reference_errors", "auto") not in ADAPT_CHOICES:
        raise RequestError("submit: option adapt_reference_errors must be one of "
                           f"{', '.join(ADAPT_CHOICES)}", "bad_payload")
    if options.get("vehicle") is not None and options["vehicle"] not in VEHICLES:
        raise RequestError(f"submit: option vehicle must be one of {', '.join(VEHICLES)}",
                           "bad_payload")
    arm = options.get("nhc_point_m")
    if arm is not None and not (isinstance(arm, list) and len(arm) == 3 and all(
            isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
            and abs(x) < 100.0 for x in arm)):
        raise RequestError("submit: option nhc_point_m must be three finite numbers (m, "
                           "vehicle axes, within 100 m)", "bad_payload")
    if "estimate_groups" in options:
        from memscal.graph.groups import parse_groups

        try:
            parse_groups(options["estimate_groups"])
        except MemscalError as exc:
            raise RequestError(f"submit: option estimate_groups: {exc}", "bad_payload") \
                from None
    for name in ("factory", "truth"):
        if options.get(name) is not None:
            try:
                CoefficientSet.from_json(options[name], f"option {name!r}")
            except MemscalError as exc:
                raise RequestError(f"submit: {exc}", "bad_payload") from None
    return options


def query_attachment(query) -> dict:
    """A query's attachment (``{"nonce"[, "t", "cert", "csig"]}``), {} if none or not JSON."""
    try:
        att = json.loads(query.attachment.to_bytes()) if query.attachment is not None else {}
    except (ValueError, TypeError):
        return {}
    return att if isinstance(att, dict) else {}


def nonce_of(att: dict) -> str:
    nonce = att.get("nonce", "")
    return nonce if isinstance(nonce, str) and len(nonce) <= 128 else ""


class Requester:
    """Who asks (a certificate's common name, "" when unknown) and the role it has."""

    def __init__(self, name: str, role: str | None):
        self.name, self.role = name, role


#: Last key segments of the requests answered without the thread pool (Service._on_query).
INLINE_REQUESTS = frozenset({"info", "status", "result", "compare", "jobs", "units", "latest",
                              "history"})

#: Reads whose answer depends only on the job store (kept until it changes; ``info``
#: reports the running workers and is not among them).
CACHED_READS = INLINE_REQUESTS - {"info"}

#: The role a request needs (anything else is a read).
NEEDS = {"upload": "submitter", "submit": "submitter", "cancel": "submitter"}


def authorize(who: Requester, parts: list[str]) -> None:
    need = NEEDS.get(parts[0] if parts[0] != "job" else parts[-1], "reader")
    if who.role is None or ROLES.index(who.role) < ROLES.index(need):
        name = f"certificate {who.name!r}" if who.name else "an unsigned or unverified query"
        raise RequestError(f"{'/'.join(parts)}: {name} "
                           f"{'has no role' if who.role is None else 'is a ' + who.role}"
                           f" here; this needs the {need} role", "forbidden")
