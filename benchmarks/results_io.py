"""The one results writer of the benchmarks: a JSON report and its Markdown, each saying when, on what machine and
from which code (git commit, and whether the tree had uncommitted changes) the numbers were measured.

Every script starts its report with :func:`run_metadata` and ends with :func:`write_report`::

    report = {**run_metadata("update_speed", device=model.device), "results": rows}
    write_report(report, RESULTS / "update_speed", markdown_lines)

Both files are written atomically (``sb3_coql.files.atomic_write_text``): a benchmark killed while writing leaves the
previous report whole, never half a JSON that a resumed run or a report-only rerun would then fail to read.
"""

import json
import os
import platform
import subprocess
from collections.abc import Callable, Hashable, Sequence
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

from sb3_coql.files import atomic_write_text

RESULTS = Path(__file__).resolve().parent / "results"
REPO = Path(__file__).resolve().parent.parent
DOCS = REPO / "docs"  # the figures the README shows
# Versions recorded with every report (distribution names, as pip knows them).
PACKAGES = ("torch", "stable-baselines3", "sb3-coql", "numpy", "gymnasium", "minari")
# Results being written are no change to the code that measured them: the result files, and the figures the
# benchmarks draw from them for the README (a table's invocation redraws its figure before it writes its report).
NOT_CODE = (":(exclude)benchmarks/results", ":(exclude,glob)docs/*.png")
MAX_CHANGED_FILES = 20


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def cpu_model() -> str:
    """The CPU's model name (Linux ``/proc/cpuinfo``), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def gpus() -> list[str]:
    """Names of the CUDA devices torch sees (none on a CPU machine)."""
    import torch as th

    if not th.cuda.is_available():
        return []
    return [th.cuda.get_device_name(index) for index in range(th.cuda.device_count())]


def machine(device: Any = None) -> dict[str, Any]:
    """
    The machine a benchmark ran on.

    :param device: the torch device the models used (``None``: not one device, e.g. worker processes)
    """
    import torch as th

    return {
        "platform": platform.platform(),
        "processor": cpu_model(),
        "cpu_count": os.cpu_count(),
        "gpus": gpus(),
        "cuda": th.version.cuda,
        "device": None if device is None else str(device),
        "torch_threads": th.get_num_threads(),
    }


def software() -> dict[str, str | None]:
    """Python's version and those of :data:`PACKAGES` (``None`` for one that is not installed)."""
    versions: dict[str, str | None] = {"python": platform.python_version()}
    for package in PACKAGES:
        try:
            versions[package] = metadata.version(package)
        except metadata.PackageNotFoundError:
            versions[package] = None
    return versions


def _git(*arguments: str) -> str:
    return subprocess.run(
        ["git", "-C", str(REPO), *arguments], capture_output=True, text=True, check=True, timeout=30
    ).stdout


def code_version() -> dict[str, Any]:
    """
    The git commit of the code that ran and whether the tree differed from it (:data:`NOT_CODE` aside: the result
    files and the figures in ``docs/``). Without git or outside a checkout: ``commit`` None and the reason.
    """
    try:
        commit = _git("rev-parse", "HEAD").strip()
        changed = [line[3:] for line in _git("status", "--porcelain", "--", ".", *NOT_CODE).splitlines()]
    except (OSError, subprocess.SubprocessError) as error:
        return {"commit": None, "dirty": None, "error": f"git failed: {error}"}
    return {"commit": commit, "dirty": bool(changed), "changed_files": changed[:MAX_CHANGED_FILES]}


def run_metadata(benchmark: str, device: Any = None) -> dict[str, Any]:
    """
    The first keys of every report: ``benchmark``, ``date`` (UTC), ``machine``, ``software`` and ``code``.

    :param benchmark: the report's name
    :param device: the torch device the models used, if one
    """
    return {
        "benchmark": benchmark,
        "date": utc_now(),
        "machine": machine(device),
        "software": software(),
        "code": code_version(),
    }


def provenance(report: dict[str, Any]) -> str:
    """One Markdown line: the date, commit, machine and versions a report records (``unknown`` for what it lacks)."""
    code, host, versions = report.get("code") or {}, report.get("machine") or {}, report.get("software") or {}
    commit = (code.get("commit") or "unknown")[:12]
    if code.get("dirty"):
        commit += " with uncommitted changes"
    gpu = f", GPU {', '.join(host['gpus'])}" if host.get("gpus") else (", no GPU" if "gpus" in host else "")
    return (
        f"Recorded {report.get('date', 'unknown')} at commit {commit} on {host.get('processor', 'unknown')} "
        f"({host.get('cpu_count', '?')} CPUs{gpu}), {host.get('platform', 'unknown')}; python "
        f"{versions.get('python', '?')}, torch {versions.get('torch', '?')}, "
        f"SB3 {versions.get('stable-baselines3', '?')}."
    )


def write_report(
    report: dict[str, Any], output: str | Path, markdown: str | Sequence[str], echo: bool = True
) -> tuple[Path, Path]:
    """
    Write ``<output>.json`` (the report) and ``<output>.md`` (``markdown`` and a provenance line).

    :param report: the results, starting with :func:`run_metadata`'s keys
    :param output: path without suffix (a suffix is replaced)
    :param markdown: the Markdown body, as one string or as lines
    :param echo: also print the Markdown
    :return: the JSON and Markdown paths
    """
    output = Path(output)
    body = markdown if isinstance(markdown, str) else "\n".join(markdown)
    text = f"{body.rstrip()}\n\n{provenance(report)}\n"
    json_path, markdown_path = output.with_suffix(".json"), output.with_suffix(".md")
    atomic_write_text(json_path, json.dumps(report, indent=2) + "\n")
    atomic_write_text(markdown_path, text)
    if echo:
        print(text, end="")
    return json_path, markdown_path


def merged_rows(output: str | Path, rows: Sequence[dict[str, Any]], key: Callable[[dict], Hashable]) -> list[dict]:
    """The rows of the report ``<output>.json`` (none if absent) with ``rows`` added, each replacing the saved row
    of the same ``key``: so that invocations that measure different rows (one per core) each keep the other's."""
    results = Path(output).with_suffix(".json")
    saved = json.loads(results.read_text())["rows"] if results.exists() else []
    added = {key(row) for row in rows}
    return [row for row in saved if key(row) not in added] + list(rows)
