"""What the flying table tools print: one JSON object (--json), the README's Markdown table
(--markdown), or both; --from-json prints a saved --json run again and flies nothing."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path


def add_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--markdown", action="store_true", help="print the README's table")
    parser.add_argument("--from-json", help="print the table of a --json run, fly nothing")


def emit(
    args: argparse.Namespace, fly: Callable[[], dict], markdown: Callable[[dict], str]
) -> dict:
    """Print what args ask for, of fly()'s result or of the saved run; that result."""
    result = json.loads(Path(args.from_json).read_text()) if args.from_json else fly()
    if args.json or not args.markdown:
        print(json.dumps(result, indent=2))
    if args.markdown:
        print(markdown(result))
    return result
