"""Entry point of the ``memscal`` console script.

Each subcommand module defines ``register(subparsers)`` which adds its parser and sets
``func(args) -> int``. Errors caused by input (:class:`memscal.errors.MemscalError`) are
printed as one clear message and exit with status 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from memscal import __version__
from memscal.errors import MemscalError

#: Subcommand modules, in the order ``--help`` lists them.
COMMAND_MODULES = (
    "memscal.cli.simulate_cmd",
    "memscal.cli.inspect_cmd",
    "memscal.cli.navigate_cmd",
    "memscal.cli.calibrate_cmd",
    "memscal.cli.ekf_cmd",
    "memscal.cli.compare_cmd",
    "memscal.cli.bench_cmd",
    "memscal.cli.noise_cmd",
    "memscal.cli.pipeline_cmd",
    "memscal.cli.serve_cmd",
    "memscal.cli.client_cmd",
    "memscal.cli.trust_cmd",
    "memscal.cli.promote_cmd",
    "memscal.cli.record_cmd",
    "memscal.cli.import_cmd",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="memscal",
        description=(
            "Calibrate MEMS IMUs in motion against a reference INS/GNSS. A calibration log is "
            "one MCAP file (docs/log-format.md); coefficients are JSON (docs/coefficients.md). "
            "All units SI, body frame FRD, navigation frame NED."),
    )
    parser.add_argument("--version", action="version", version=f"memscal {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except MemscalError as exc:
        print(f"memscal {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"memscal {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
