"""The input-file options that several commands share (``--factory``, ``--noise``,
``--truth``) and their loading, so each means one thing everywhere: a factory coefficients
file (the prior), a noise file of ``memscal noise``, known true coefficients (simulation).

Public names: add_factory_option, add_noise_option, add_truth_option, load_inputs, vec3.
"""

from __future__ import annotations

import argparse
import math

FACTORY_HELP = ("factory coefficients of raw data (prior mean and sigma); default: the log's "
                "factory_coefficients (already applied) or broad defaults")
NOISE_HELP = ("noise file of `memscal noise`: its white-noise densities and drift models "
              "replace those of the prior")
TRUTH_HELP = "known true coefficients (simulation): report the errors in sigmas"


def vec3(text: str) -> tuple[float, float, float]:
    """argparse type of 'x,y,z': three finite numbers."""
    try:
        parts = [float(x) for x in text.split(",")]
    except ValueError:
        parts = []
    if len(parts) != 3 or not all(math.isfinite(x) for x in parts):
        raise argparse.ArgumentTypeError(f"{text!r}: expected three comma-separated numbers, "
                                         "e.g. 0.5,0,-0.2")
    return parts[0], parts[1], parts[2]


def add_factory_option(p, help: str = FACTORY_HELP) -> None:
    p.add_argument("--factory", metavar="F.json", help=help)


def add_noise_option(p, help: str = NOISE_HELP) -> None:
    p.add_argument("--noise", metavar="NOISE.json", help=help)


def add_truth_option(p, help: str = TRUTH_HELP) -> None:
    p.add_argument("--truth", metavar="TRUTH.json", help=help)


def load_inputs(args) -> tuple:
    """(factory, noise, truth) of the parsed options (None where an option is absent or
    not offered by the command); a bad file raises the reader's error naming it."""
    from memscal.coefficients import load_coefficients
    from memscal.noise.model import load_noise

    factory, noise, truth = (getattr(args, k, None) for k in ("factory", "noise", "truth"))
    return (load_coefficients(factory) if factory else None,
            load_noise(noise) if noise else None,
            load_coefficients(truth) if truth else None)
