"""What every `enkmp` command shares: the errors `main` turns into exit codes, the argument
types, and the check that an output path can be written before anything runs.

The bottom of the command-line package: `enkmp_cli.app`, `enkmp_cli.suite` and
`enkmp_cli.commonroad` import it, and it imports none of them.
"""
from __future__ import annotations

import argparse
import json
import os
from pathlib import Path


class UsageError(Exception):
    """Bad input from the user: reported in one line, exit code 2."""


class RunFailed(Exception):
    """A run that a table or figure needs failed (an error row): reported in one line, exit code 1."""


def int_at_least(low: int):
    """An argparse type: an integer >= low."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"{value} must be >= {low}")
        return value
    return parse


positive_int, nonneg_int = int_at_least(1), int_at_least(0)


def key_value(text: str) -> tuple[str, object]:
    """KEY=VALUE, the value read as JSON when it parses (numbers, true/false), else as text."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"{text!r} is not KEY=VALUE")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def comma_names(text: str) -> list[str]:
    """A comma-separated list of names (spaces ignored, empty entries dropped)."""
    return [t for t in text.replace(" ", "").split(",") if t]


def comma_ints(text: str) -> list[int]:
    """An argparse type: a non-empty comma-separated list of integers >= 1."""
    try:
        values = [int(t) for t in comma_names(text)]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of integers") from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"{text!r} must list integers >= 1")
    return values


def writable_target(path: str, flag: str = "--json") -> None:
    """Raise `UsageError` (naming `flag`) unless a file can be written at `path`."""
    parent = Path(path).resolve().parent
    if Path(path).is_dir():
        raise UsageError(f"{flag}: {path} is a directory")
    existing = parent
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir() or not os.access(existing, os.W_OK):
        raise UsageError(f"{flag}: cannot write to {parent}")
