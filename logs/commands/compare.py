"""``wmr-logs compare RUN...``: the key figures of several runs side by side (Markdown)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from logs.commands import file_progress
from logs.summary import RunLogs, key_figures, summarize_run


def format_comparison(names: Sequence[str], summaries: Sequence[dict[str, Any]]) -> str:
    """Return a Markdown table: one row per key figure, one column per run."""
    columns = [dict(key_figures(summary)) for summary in summaries]
    labels = list(columns[0]) if columns else []
    lines = ["| figure | " + " | ".join(names) + " |",
             "|---|" + "---:|" * len(names)]
    lines += [f"| {label} | " + " | ".join(column[label] for column in columns) + " |"
              for label in labels]
    return "\n".join(lines)


def _column_names(folders: Sequence[Path]) -> list[str]:
    """Folder names, or the paths as given where two runs share a name."""
    names = [folder.resolve().name for folder in folders]
    return [name if names.count(name) == 1 else str(folder)
            for name, folder in zip(names, folders, strict=True)]


def _do_compare(args: argparse.Namespace) -> int:
    runs = [RunLogs(folder, file_progress("wmr-logs compare")) for folder in args.runs]
    summaries = [summarize_run(run, window_start_s=args.window_start) for run in runs]
    print(format_comparison(_column_names([run.folder for run in runs]), summaries))
    return 0


def add_subparser(subparsers: Any) -> None:
    """Add ``compare`` to ``subparsers``."""
    parser = subparsers.add_parser("compare", help="key figures of several runs side by side",
                                   description=__doc__)
    parser.add_argument("runs", metavar="RUN", nargs="+", help="run folders")
    parser.add_argument("--window-start", type=float, metavar="S",
                        help="start of the steady-state window [s] (default: a third of "
                             "each run, at most 20 s)")
    parser.set_defaults(func=_do_compare)
