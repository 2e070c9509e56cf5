"""``wmr-logs report RUN [--out DIR]``: PNG plots of a run and a Markdown report embedding them."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from logs.commands import file_progress
from logs.report import write_report
from logs.summary import RunLogs


def _do_report(args: argparse.Namespace) -> int:
    progress = ((lambda line: print(f"wmr-logs report: {line}", file=sys.stderr, flush=True))
                if sys.stderr.isatty() else None)
    result = write_report(RunLogs(args.run, file_progress("wmr-logs report")), args.out, progress)
    print(f"wrote {result.markdown} with {len(result.figures)} figures")
    by_reason: dict[str, list[str]] = {}
    for name, reason in result.skipped.items():
        by_reason.setdefault(reason, []).append(name)
    for reason, names in by_reason.items():
        print(f"not drawn ({reason}): {', '.join(names)}")
    return 0


def add_subparser(subparsers: Any) -> None:
    """Add ``report`` to ``subparsers``."""
    parser = subparsers.add_parser("report", help="plots and a Markdown report of a run",
                                   description=__doc__)
    parser.add_argument("run", metavar="RUN", help="run folder")
    parser.add_argument("--out", metavar="DIR", help="report folder (default: RUN/report)")
    parser.set_defaults(func=_do_report)
