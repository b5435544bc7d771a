"""The README's results tables are its reports' tables (benchmarks/sync_readme.py)."""

import re

import pytest

from tests.benchmark_modules import load_benchmark

sync_readme = load_benchmark("sync_readme")

REPORT = """# A table

**Success rate, final** (the protocol)

| | a | b |
|---|---|---|
| CoQL | 0.90 | 0.80 |

**Return, final**

| | a | b |
|---|---|---|
| CoQL | -30.0 | -40.0 |
"""


def marked(title: str, *table: str) -> str:
    lines = ["Intro.", "", f"<!-- table: results/r.md | {title} -->", *table, "", "<!-- end table -->", "Next."]
    return "\n".join(lines)


def test_every_marked_readme_table_is_its_reports():
    text = sync_readme.README.read_text()
    assert text.count("<!-- table: ") >= 10, "the navigation tables are marked"
    _, changed = sync_readme.synced(text)
    assert changed == [], f"README tables differ from their reports; run python benchmarks/sync_readme.py: {changed}"


def test_a_stale_table_is_replaced_by_the_reports_and_named(tmp_path):
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "r.md").write_text(REPORT)
    stale = marked("Return, final", "| | a | b |", "|---|---|---|", "| CoQL | -31.0 | -40.0 |")
    text, changed = sync_readme.synced(stale, tmp_path)
    assert changed == ["results/r.md | Return, final"]
    assert "| CoQL | -30.0 | -40.0 |" in text and "-31.0" not in text
    assert text.startswith("Intro.") and text.endswith("Next."), "the prose around the table is kept"
    assert sync_readme.synced(text, tmp_path) == (text, []), "a synced README is a fixed point"


def test_a_marker_inside_a_list_item_keeps_its_table_in_the_item(tmp_path):
    (tmp_path / "r.md").write_text(REPORT)
    item = "\n".join(["- A bullet:", "", "  <!-- table: r.md | Return, final -->", "  <!-- end table -->", "  More."])
    text, changed = sync_readme.synced(item, tmp_path)
    assert changed == ["r.md | Return, final"]
    assert text.splitlines()[3:7] == ["  | | a | b |", "  |---|---|---|", "  | CoQL | -30.0 | -40.0 |", ""]
    assert text.endswith("  <!-- end table -->\n  More.") and sync_readme.synced(text, tmp_path) == (text, [])
    # The end marker belongs to its indentation: one at another is no end.
    with pytest.raises(sync_readme.ReportTableError, match="has no '  <!-- end table -->'"):
        sync_readme.synced(item.replace("  <!-- end table -->", "<!-- end table -->"), tmp_path)


def test_the_title_picks_its_own_table(tmp_path):
    (tmp_path / "r.md").write_text(REPORT)
    assert sync_readme.report_table(tmp_path / "r.md", "Success rate, final") == [
        "| | a | b |", "|---|---|---|", "| CoQL | 0.90 | 0.80 |"
    ]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (marked("Success rate, final"), None),
        (marked("Median, final"), "no line starts with '**Median, final'"),
        ("<!-- table: results/r.md | Success rate, final -->\n| |", "has no '<!-- end table -->'"),
        ("<!-- table: results/missing.md | Success rate -->\n<!-- end table -->", "missing.md: no such report"),
    ],
)
def test_bad_markers_name_the_problem(tmp_path, text, message):
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "r.md").write_text(REPORT)
    if message is None:
        assert "| CoQL | 0.90 | 0.80 |" in sync_readme.synced(text, tmp_path)[0]
        return
    with pytest.raises(sync_readme.ReportTableError, match=re.escape(message)):
        sync_readme.synced(text, tmp_path)


def test_check_exits_naming_the_stale_table(tmp_path, monkeypatch):
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "r.md").write_text(REPORT)
    readme = tmp_path / "README.md"
    readme.write_text(marked("Return, final", "| old |"))
    monkeypatch.setattr(sync_readme, "REPO", tmp_path)
    with pytest.raises(SystemExit, match=re.escape("results/r.md | Return, final")):
        sync_readme.main(["--readme", str(readme), "--check"])
    assert "| old |" in readme.read_text(), "--check changes nothing"
