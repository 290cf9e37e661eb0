"""Argument types shared by the command line's parsers (argparse only, no other imports: every command loads it)."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any


def csv_list(conv: Callable[[str], Any], what: str):
    """An argparse type: comma-separated values, each converted by ``conv``; ``what`` names them in errors."""
    def parse(text: str) -> list:
        try:
            vals = [conv(v.strip()) for v in text.split(",") if v.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated {what}, got {text!r}") from None
        if not vals:
            raise argparse.ArgumentTypeError(f"no {what} in {text!r}")
        return vals
    return parse
