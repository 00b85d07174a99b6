"""Every command's --help is formatted without an error (argparse expands % in help texts:
a data-sheet description with "1 %" in it made ``memscal simulate --help`` a traceback)."""

from __future__ import annotations

import argparse

from memscal.cli.main import build_parser


def _parsers(p: argparse.ArgumentParser, path=("memscal",)):
    yield path, p
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            for name, sub in a.choices.items():
                yield from _parsers(sub, (*path, name))


def test_every_help_text_formats():
    seen = 0
    for path, p in _parsers(build_parser()):
        text = p.format_help()
        assert "usage:" in text, " ".join(path)
        seen += 1
    assert seen > 15
