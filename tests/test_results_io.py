"""The provenance every benchmark report records: which code measured it."""

import subprocess

from tests.benchmark_modules import load_benchmark


def _git(repo, *arguments):
    subprocess.run(["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t", *arguments], check=True,
                   capture_output=True)


def test_a_report_is_dirty_for_changed_code_but_not_for_the_results_and_figures_benchmarks_write(
    tmp_path, monkeypatch
):
    results_io = load_benchmark("results_io")
    files = {"benchmarks/results/table.json": "{}", "docs/table.png": "png", "docs/notes.md": "notes",
             "sb3_coql/algorithm.py": "x = 1"}
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", ".")
    _git(tmp_path, "commit", "-qm", "code")
    monkeypatch.setattr(results_io, "REPO", tmp_path)

    (tmp_path / "benchmarks/results/table.json").write_text('{"rows": []}')
    (tmp_path / "benchmarks/results/new_run.json").write_text("{}")
    (tmp_path / "docs/table.png").write_text("redrawn")
    clean = results_io.code_version()
    assert clean["dirty"] is False, clean["changed_files"]

    (tmp_path / "docs/notes.md").write_text("edited")
    (tmp_path / "sb3_coql/algorithm.py").write_text("x = 2")
    dirty = results_io.code_version()
    assert dirty["dirty"] is True
    assert sorted(dirty["changed_files"]) == ["docs/notes.md", "sb3_coql/algorithm.py"]
