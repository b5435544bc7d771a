"""
Crash-safe writes: a file or a folder appears under its final name complete, or not at all.

A process killed in the middle of a write (out of memory, pre-empted on a cluster, Ctrl-C) must never leave a
truncated model, results file or dataset where a good one was. Everything here writes beside the target (same
folder, so the same filesystem), flushes to disk, and renames into place with ``os.replace``, which POSIX and
Windows make atomic: a reader sees the old file or the new one, never half of one. A folder that replaces a
folder is swapped in with Linux's atomic exchange (``renameat2``), since ``os.replace`` cannot rename over a
non-empty folder.

The lowest layer of the package: it imports nothing from ``sb3_coql``, so that every other module
(``datasets``, ``common``, the benchmarks) can use it.
"""

import contextlib
import ctypes
import errno
import json
import os
import re
import secrets
import shutil
import socket
import stat
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any, NamedTuple

# Leftovers of a write that died are hidden names (Minari, ls and glob skip them) that say whose they were:
# ".<target name>.<host>-<pid>.<random>.tmp" for files, ".<target name>.<host>-<pid>.<random>.partial" for folders.
_TEMPORARY_SUFFIX = ".tmp"
_PARTIAL_SUFFIX = ".partial"
# A complete folder that ``atomic_directory(replace=True)`` moved aside for the one it is putting in its place.
_REPLACED_SUFFIX = ".old"
# Inside a partial folder: what is being built, by whom, since when (read by ``interrupted_builds``).
BUILD_MARKER = ".build-in-progress.json"


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9_-]", "_", socket.gethostname()) or "host"


def _owner_tag() -> str:
    return f"{_host()}-{os.getpid()}"


def _hidden_name(target: Path, suffix: str) -> str:
    return f".{target.name}.{_owner_tag()}.{secrets.token_hex(4)}{suffix}"


def _leftover_pattern(target: Path, suffix: str) -> re.Pattern[str]:
    return re.compile(
        rf"^\.{re.escape(target.name)}\.(?P<host>[A-Za-z0-9_-]+)-(?P<pid>\d+)\.[0-9a-f]{{8}}{re.escape(suffix)}$"
    )


def _process_is_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    except OSError:
        return False
    return True


def _left_by_dead_process(match: re.Match[str]) -> bool:
    """Whether a leftover was left by a process of this machine that no longer runs (another host's is left alone)."""
    return match["host"] == _host() and not _process_is_alive(int(match["pid"]))


def fsync_directory(folder: str | os.PathLike[str]) -> None:
    """
    Flush ``folder``'s entries to disk, so that a rename into it survives a power cut, not only a crash.

    A no-op where directories cannot be opened (Windows), whose ``os.replace`` needs no such step.
    """
    try:
        descriptor = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(descriptor)
    except OSError:
        pass
    finally:
        os.close(descriptor)


def remove_stale_temporaries(path: str | os.PathLike[str]) -> list[Path]:
    """
    Delete the temporary files that writes of ``path`` by processes of this machine that died (killed mid-write)
    left beside it; a live writer's and another machine's are kept.

    :param path: the target file
    :return: the files removed
    """
    target = Path(path)
    pattern = _leftover_pattern(target, _TEMPORARY_SUFFIX)
    removed = []
    if target.parent.is_dir():
        for candidate in target.parent.iterdir():
            match = pattern.match(candidate.name)
            if match and _left_by_dead_process(match) and candidate.is_file():
                with contextlib.suppress(FileNotFoundError):
                    candidate.unlink()
                    removed.append(candidate)
    return removed


@contextlib.contextmanager
def _temporary_beside(target: Path) -> Iterator[Path]:
    """A new empty hidden file beside ``target``, renamed to ``target`` if the block ends well, else removed."""
    if target.is_symlink():  # replace the file the link points to, and keep the link (as open(target, "w") does)
        target = Path(os.path.realpath(target))
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(target)
    temporary = target.parent / _hidden_name(target, _TEMPORARY_SUFFIX)
    # O_EXCL: never write into someone else's file; mode 0o666 lets the umask decide, as open() does.
    os.close(os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    try:
        if target.exists():  # a rewritten file keeps its permissions, as with open(target, "w")
            os.chmod(temporary, stat.S_IMODE(target.stat().st_mode))
        yield temporary
        os.replace(temporary, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            temporary.unlink()
        raise
    fsync_directory(target.parent)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """
    A temporary path beside ``path`` to write to (for libraries that take a file name, e.g. ``h5py.File``); when
    the block ends without an error, the file is flushed to disk and renamed to ``path``.

    If the block raises, the temporary file is removed and ``path`` is left as it was (missing, or the previous
    version). If the process is killed, ``path`` is also as it was, and only a hidden temporary file remains, which
    the next write of the same path removes. The file gets the permissions a plain ``open(path, "w")`` would give.
    Libraries that change the name they are given (``np.savez`` adds ``.npz``) need :func:`atomic_write` and a file.

    Example::

        with atomic_path("data.hdf5") as temporary, h5py.File(temporary, "w") as file:
            file["returns"] = returns

    :param path: the final file; its folder is created if needed
    :yield: the temporary path (the file exists, empty)
    """
    with _temporary_beside(Path(path)) as temporary:
        yield temporary
        with open(temporary, "rb+") as written:
            os.fsync(written.fileno())


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "w", encoding: str | None = None) -> Iterator[IO[Any]]:
    """
    Open a temporary file beside ``path`` for writing; when the block ends without an error, it is flushed to disk
    and renamed to ``path``, so ``path`` always holds a complete file (see :func:`atomic_path`).

    Example::

        with atomic_write("summary.json") as file:
            json.dump(summary, file, indent=2)

    :param path: the final file; its folder is created if needed
    :param mode: ``"w"`` (text), ``"wb"`` (bytes) or ``"w+b"`` (bytes, readable and seekable, e.g. for ``zipfile``)
    :param encoding: text mode only; ``"utf-8"`` when not given
    :yield: the open file (closed by the context manager)
    """
    if mode not in ("w", "wb", "w+b", "wb+", "w+"):
        raise ValueError(f"atomic_write writes a new file: mode must be 'w', 'w+', 'wb' or 'w+b', got {mode!r}")
    if "b" not in mode and encoding is None:
        encoding = "utf-8"
    with _temporary_beside(Path(path)) as temporary, open(temporary, mode, encoding=encoding) as file:
        yield file
        file.flush()
        os.fsync(file.fileno())


def atomic_write_text(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_write`)."""
    with atomic_write(path, "w", encoding=encoding) as file:
        file.write(text)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_write`)."""
    with atomic_write(path, "wb") as file:
        file.write(data)


def atomic_write_json(path: str | os.PathLike[str], value: Any, **dumps_kwargs: Any) -> None:
    """Write ``value`` as JSON to ``path`` atomically; ``dumps_kwargs`` go to ``json.dumps`` (e.g. ``indent=2``)."""
    atomic_write_text(path, json.dumps(value, **dumps_kwargs) + "\n")


class InterruptedBuild(NamedTuple):
    """What a build that died left: its partial folder, and who started it when (from its marker)."""

    partial: Path
    target: Path
    host: str
    pid: int
    started: float | None

    def describe(self) -> str:
        """One sentence for an error message: where the partial folder is and when the build started."""
        started = (
            "at an unknown time"
            if self.started is None
            else time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(self.started))
        )
        return (
            f"a build of {self.target} started {started} by process {self.pid} on {self.host} stopped before it "
            f"finished, leaving only the partial folder {self.partial}"
        )


def _fsync_tree(folder: Path) -> None:
    for root, _, names in os.walk(folder):
        for name in names:
            file = Path(root, name)
            if file.is_symlink() or not file.is_file():
                continue
            with open(file, "rb") as opened:
                os.fsync(opened.fileno())
        fsync_directory(root)


def _staging_base(target: Path, root: Path | None) -> tuple[Path, Path | None]:
    """The folder the staging folder goes in, and the path of the target inside the staging folder (if ``root``)."""
    if root is None:
        return target.parent, None
    try:
        inner = target.relative_to(root)
    except ValueError as error:
        raise ValueError(f"atomic_directory: target {target} is not inside root {root}") from error
    if inner == Path("."):
        raise ValueError(f"atomic_directory: target {target} must be a folder below root {root}, not root itself")
    return root, inner


_RENAME_EXCHANGE = 2  # linux/fs.h


def _exchange(first: Path, second: Path) -> bool:
    """
    Swap two existing folders atomically (Linux ``renameat2(RENAME_EXCHANGE)``, kernel 3.15+); whether it did.

    ``os.replace`` cannot put a folder over a non-empty one, so without this a rebuild moves the old folder aside
    and then the new one in, and a reader between the two renames finds nothing. False where the C library, the
    kernel or the filesystem has no exchange (macOS, Windows, some network filesystems): the caller falls back.
    """
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (AttributeError, OSError, TypeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    at_current_directory = -100  # AT_FDCWD
    result = renameat2(
        at_current_directory, os.fsencode(first), at_current_directory, os.fsencode(second), _RENAME_EXCHANGE
    )
    if result == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
        return False
    raise OSError(code, f"could not swap {first} and {second}: {os.strerror(code)}")


@contextlib.contextmanager
def atomic_directory(
    target: str | os.PathLike[str], root: str | os.PathLike[str] | None = None, replace: bool = False
) -> Iterator[Path]:
    """
    Build a folder (a dataset) in a hidden staging folder and rename it to ``target`` only once the block ends
    without an error: ``target`` never exists half-built.

    If the block raises, the staging folder is removed. If the process is killed, ``target`` is left as it was
    (missing, or the previous complete version when ``replace``), and the hidden staging folder remains with a
    marker saying what it was building; :func:`interrupted_builds` finds it, so the next build or load can say
    what happened, and :func:`remove_interrupted_builds` (called here before every build) removes it.

    Two layouts:

    - ``root=None``: the block writes the contents of ``target`` into the yielded folder, a hidden sibling of
      ``target``.
    - ``root`` given (a folder above ``target``): the yielded folder stands for ``root``, and the block builds
      ``<yielded>/<target relative to root>``. This fits libraries that write to a fixed layout under a root they
      read from an environment variable: Minari writes ``$MINARI_DATASETS_PATH/<dataset id>``, so point
      ``MINARI_DATASETS_PATH`` at the yielded folder while creating the dataset, with
      ``target=get_dataset_path(id)`` and ``root=get_dataset_path()``. The staging folder sits in ``root`` as a
      hidden folder, which Minari's listing skips.

    :param target: the final folder
    :param root: see above
    :param replace: whether a complete ``target`` that already exists is replaced; the old one is removed only
        after the new one is in place, so a rebuild that dies keeps the old one. On Linux the two are swapped in
        one atomic step, so a reader always finds a complete ``target``; where no such swap exists, the old one is
        moved aside first, and a kill between the two renames leaves it hidden until the next build of ``target``
        puts it back (:func:`remove_interrupted_builds`). Without ``replace``, an existing target raises
        ``FileExistsError`` before anything is built.
    :yield: the staging folder (exists, empty but for the hidden marker)
    """
    target = Path(target)
    root_path = None if root is None else Path(root)
    base, inner = _staging_base(target, root_path)
    if target.exists() and not replace:
        raise FileExistsError(
            f"{target} already exists: pass replace=True to rebuild it (the old one is kept until the new one is "
            "complete)"
        )
    base.mkdir(parents=True, exist_ok=True)
    remove_interrupted_builds(target, root_path)
    staging = base / _hidden_name(target, _PARTIAL_SUFFIX)
    staging.mkdir()
    marker = {"target": str(target), "host": _host(), "pid": os.getpid(), "started": time.time()}
    (staging / BUILD_MARKER).write_text(json.dumps(marker))
    try:
        yield staging
        built = staging if inner is None else staging / inner
        if not built.is_dir():
            raise FileNotFoundError(
                f"atomic_directory: the build wrote nothing at {built}, where {target} was expected "
                f"(with root={root_path}, build <staging folder>/{inner})"
            )
        if inner is None:
            (staging / BUILD_MARKER).unlink()
        _fsync_tree(built)
        target.parent.mkdir(parents=True, exist_ok=True)
        old = None
        if not target.exists():
            os.replace(built, target)
        elif _exchange(built, target):
            old = built  # one syscall swapped them: no reader ever saw no target
        else:  # no atomic swap here: two renames, and a kill between them is put right by the next build
            old = target.parent / _hidden_name(target, _REPLACED_SUFFIX)
            os.replace(target, old)
            os.replace(built, target)
        fsync_directory(target.parent)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        if inner is not None:
            shutil.rmtree(staging, ignore_errors=True)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def interrupted_builds(
    target: str | os.PathLike[str], root: str | os.PathLike[str] | None = None
) -> list[InterruptedBuild]:
    """
    The partial folders that builds of ``target`` (with :func:`atomic_directory`, same ``root``) left when they
    died, oldest first; a build still running in a live process of this machine is not listed.

    :param target: the folder the builds were to create
    :param root: as given to :func:`atomic_directory`
    """
    target = Path(target)
    base, _ = _staging_base(target, None if root is None else Path(root))
    pattern = _leftover_pattern(target, _PARTIAL_SUFFIX)
    found = []
    if base.is_dir():
        for candidate in base.iterdir():
            match = pattern.match(candidate.name)
            if not match or not candidate.is_dir():
                continue
            if match["host"] == _host() and _process_is_alive(int(match["pid"])):
                continue
            try:
                marker = json.loads((candidate / BUILD_MARKER).read_text())
            except (OSError, ValueError):
                marker = {}  # died before writing its marker: an empty folder of a build with this name
            # With a shared root, another target of the same last name (hopper/medium-v0, walker2d/medium-v0)
            # stages beside this one: its marker names its own target.
            if isinstance(marker, dict) and marker.get("target", str(target)) != str(target):
                continue
            try:
                started = float(marker["started"])
            except (KeyError, TypeError, ValueError):
                started = None
            found.append(InterruptedBuild(candidate, target, match["host"], int(match["pid"]), started))
    return sorted(found, key=lambda build: (build.started is None, build.started or 0.0))


def remove_interrupted_builds(target: str | os.PathLike[str], root: str | os.PathLike[str] | None = None) -> list[Path]:
    """
    Delete what builds of ``target`` that died on this machine left (see :func:`interrupted_builds`); another
    machine's partial folders (a shared filesystem) are left alone.

    A rebuild (``replace=True``) killed in the instant between moving the old ``target`` aside and moving the
    new one in leaves no ``target``: the old complete folder is put back.

    :return: the partial folders removed
    """
    target = Path(target)
    _put_back_replaced(target)
    removed = []
    for build in interrupted_builds(target, root):
        if build.host == _host():
            shutil.rmtree(build.partial, ignore_errors=True)
            removed.append(build.partial)
    return removed


def _put_back_replaced(target: Path) -> None:
    pattern = _leftover_pattern(target, _REPLACED_SUFFIX)
    if not target.parent.is_dir():
        return
    for candidate in sorted(target.parent.iterdir()):
        match = pattern.match(candidate.name)
        if match and _left_by_dead_process(match) and candidate.is_dir():
            if target.exists():
                shutil.rmtree(candidate, ignore_errors=True)
            else:
                os.replace(candidate, target)
