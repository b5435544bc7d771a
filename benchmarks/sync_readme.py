"""
Copy the results tables the README shows from the committed reports, so that its numbers are the reports' numbers.

A table in the README is marked with the report it comes from and the bold title above the table there::

    <!-- table: benchmarks/results/navigation/single.md | Success rate, final, stochastic -->
    | | nav-opt | ...

    <!-- end table -->

``python benchmarks/sync_readme.py`` rewrites every marked table from its report (the first table after the report's
first line that starts with ``**<title>``; a marker indented inside a list item gets its table at its indentation,
and ends at an end marker indented the same, so the table stays in the item); ``--check`` changes nothing and exits
1 naming each table that differs, as ``tests/test_readme_reports.py`` does. The prose around a table (what the
numbers say) is not generated: it is written from the tables, and quotes them.
"""

import argparse
import re
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"
BEGIN = re.compile(r"^(?P<indent> *)<!-- table: (?P<report>[^|]+?) \| (?P<title>.+?) -->$")
END = "<!-- end table -->"


class ReportTableError(ValueError):
    """A marker that names a report or a table that does not exist, or a marker left open."""


def report_table(report: Path, title: str) -> list[str]:
    """The lines of the first Markdown table after the first line of ``report`` that starts with ``**<title>``."""
    if not report.is_file():
        raise ReportTableError(f"{report}: no such report (run its benchmark, or fix the marker's path)")
    lines = report.read_text().splitlines()
    starts = [index for index, line in enumerate(lines) if line.startswith(f"**{title}")]
    if not starts:
        raise ReportTableError(f"{report}: no line starts with '**{title}' (the report's bold titles name its tables)")
    table: list[str] = []
    for line in lines[starts[0] + 1 :]:
        if line.startswith("|"):
            table.append(line)
        elif table:
            break
    if not table:
        raise ReportTableError(f"{report}: no table follows '**{title}'")
    return table


def synced(text: str, repo: Path | None = None) -> tuple[str, list[str]]:
    """``text`` with every marked table replaced by its report's (paths relative to ``repo``, default the
    repository), and the markers ``report | title`` that changed."""
    repo = repo or REPO
    out: list[str] = []
    changed: list[str] = []
    lines = text.splitlines()
    index = 0
    while index < len(lines):
        line = lines[index]
        out.append(line)
        index += 1
        match = BEGIN.match(line)
        if not match:
            continue
        indent = match["indent"]
        end = next((j for j in range(index, len(lines)) if lines[j] == indent + END), None)
        if end is None:
            raise ReportTableError(f"'{line}' has no '{indent + END}' after it")
        # The blank line ends the table: GFM would take the marker for one more row of it.
        table = [indent + row for row in report_table(repo / match["report"], match["title"])] + [""]
        if lines[index:end] != table:
            changed.append(f"{match['report']} | {match['title']}")
        out.extend(table)
        index = end
    return "\n".join(out) + ("\n" if text.endswith("\n") else ""), changed


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--readme", type=Path, default=README)
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 if a table differs")
    args = parser.parse_args(argv)
    text, changed = synced(args.readme.read_text())
    if args.check:
        if changed:
            sys.exit("README tables differ from their reports (run python benchmarks/sync_readme.py):\n"
                     + "\n".join(changed))
        return
    args.readme.write_text(text)
    print(f"{len(changed)} tables updated" + "".join(f"\n  {marker}" for marker in changed))


if __name__ == "__main__":
    main()
