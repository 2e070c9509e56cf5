"""``wmr-logs summary RUN [--json]``: the run's tracking, timing and estimator figures."""

from __future__ import annotations

import argparse
import json
from typing import Any

from logs.commands import file_progress
from logs.summary import RunLogs, format_summary_table, summarize_run


def _do_summary(args: argparse.Namespace) -> int:
    summary = summarize_run(RunLogs(args.run, file_progress("wmr-logs summary")),
                            window_start_s=args.window_start)
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True))
    else:
        print(format_summary_table(summary))
    return 0


def add_subparser(subparsers: Any) -> None:
    """Add ``summary`` to ``subparsers``."""
    parser = subparsers.add_parser("summary", help="tracking, timing and estimator figures",
                                   description=__doc__)
    parser.add_argument("run", metavar="RUN", help="run folder")
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("--window-start", type=float, metavar="S",
                        help="start of the steady-state window [s] (default: a third of the "
                             "run, at most 20 s)")
    parser.set_defaults(func=_do_summary)
