"""Result files: CSV tables, and result folders that never put a user's files at risk.

A result folder is claimed before anything is computed, written in a private temporary
folder next to it, and published under its final name only when complete:

* **Claim** (:func:`atomic_directory` on entry): the name is checked (not ``.``, ``..``,
  the current folder or one of its parents); an existing folder may be replaced only with
  ``overwrite`` and only if spinestab wrote it (its marker :data:`MARKER` lists every file
  spinestab put there with its size and modification time, the folder holds nothing else,
  and no file was changed since); the temporary folder is created
  at once, so an unwritable location or too little free space fails before any work.
* **Write**: the caller fills the temporary folder. If the block raises (an error, Ctrl-C,
  SIGTERM turned into an exception), the temporary folder is removed and nothing is
  published.
* **Publish** (on exit): under an exclusive lock on the parent folder, the final name must
  still be what it was at the claim (absent, empty, or the same spinestab folder);
  otherwise another run got there first and this one fails without touching it. The
  temporary folder is renamed into place (a replaced folder is renamed aside first and
  removed after), so a reader sees either the old folder or the new one, never a mixture.
* **Leftovers**: each temporary folder carries its owner (host, process id, process start,
  start time). A run killed outright (SIGKILL, power loss) leaves its temporary folder;
  the next run into the same parent removes those whose owner process on this host is
  gone.

Folders and files are created with the process umask, like any file the user creates.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import fcntl
import json
import os
import shutil
import signal
import socket
import stat
import sys
import threading
import uuid
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from spinestab.errors import InputError, OutputError, SpinestabWarning

#: Marker file of a spinestab result folder: tool, format version, run id, files written.
MARKER = ".spinestab-result.json"
#: The marker of a study folder (``spinestab study``, written in place; spinestab.study.store).
STUDY_MARKER = ".spinestab-study.json"
#: Version of the marker's format.
FORMAT_VERSION = 1
#: Suffix of temporary folders (``.<name>.spinestab-<run id>.tmp``).
_TMP_SUFFIX = ".tmp"
#: Suffix of a replaced result folder while it is removed (``.<name>.spinestab-<id>.old``).
_OLD_SUFFIX = ".old"
_TMP_TAG = ".spinestab-"
#: At most this many offending entries are named in a message.
_NAMED = 5


#: Rows of a table formatted at once by :func:`write_table` (its memory is that of a block,
#: not of the whole table).
TABLE_ROWS_PER_BLOCK = 4096


def write_table(path: str | os.PathLike, columns: dict[str, np.ndarray], fmt: str = "%.9g") -> None:
    """Write equal-length 1-D arrays as a CSV with the dict keys as header.

    Written in blocks of :data:`TABLE_ROWS_PER_BLOCK` rows: the same bytes as one
    ``np.savetxt`` of the whole table, without a copy of all its columns side by side.
    """
    names = list(columns)
    cols = [np.asarray(columns[k], dtype=float) for k in names]
    n = cols[0].shape[0] if cols else 0
    with open(path, "w", encoding="utf-8", newline="") as fh:
        fh.write(",".join(names) + "\n")
        for start in range(0, n, TABLE_ROWS_PER_BLOCK):
            block = np.column_stack([c[start : start + TABLE_ROWS_PER_BLOCK] for c in cols])
            np.savetxt(fh, block, delimiter=",", fmt=fmt)


def _package_folder() -> Path:
    return Path(__file__).resolve().parents[1]


def check_output_file(path: str | os.PathLike, *, overwrite: bool, inputs=(), others=()) -> Path:
    """Check an output file before any work: not a folder, in an existing folder, absent
    unless ``overwrite``, not one of the command's ``inputs`` (files it reads: replacing
    one would lose it), not inside the installed package, and not the same file as any of
    ``others`` (the command's other outputs).

    Raises
    ------
    InputError
        It is an input, another output of the command, or a file of the package.
    OutputError
        It is a folder, its folder does not exist, or it exists without ``overwrite``.
    """
    path = Path(path)
    resolved = path.resolve()
    for given in inputs:
        if given is not None and Path(given).exists() and Path(given).resolve() == resolved:
            raise InputError(
                f"output file {str(path)!r} is the input {str(given)!r}; choose another name"
            )
    for other in others:
        if Path(other).resolve() == resolved:
            raise InputError(
                f"output file {str(path)!r} is named twice (as two of the command's outputs); "
                "choose two names"
            )
    if _package_folder() in resolved.parents:
        raise InputError(
            f"output file {str(path)!r} is inside the spinestab package "
            f"({_package_folder()}); choose a folder of your own"
        )
    _check_destination(path, overwrite)
    return path


def _check_destination(path: Path, overwrite: bool) -> None:
    """An output file's place: not a folder, in an existing folder, absent unless
    ``overwrite`` (:class:`OutputError` otherwise)."""
    if path.is_dir():
        raise OutputError(f"output file {str(path)!r} is a folder; name a file")
    if not path.parent.is_dir():
        raise OutputError(f"cannot write {str(path)!r}: no folder {str(path.parent)!r}")
    if path.exists() and not overwrite:
        raise OutputError(f"output file {str(path)!r} exists; pass --overwrite to replace it")


def write_file_atomically(path: str | os.PathLike, data: bytes, *, overwrite: bool) -> Path:
    """Write one output file: into a temporary file next to it, then renamed into place, so
    a reader never sees half a file. An existing ``path`` is replaced only with
    ``overwrite`` (the user named it); a folder in the way is never touched.

    Raises
    ------
    OutputError
        ``path`` exists (without ``overwrite``) or is a folder, or the write failed
        (nothing is left behind).
    """
    return write_files_atomically([(path, data)], overwrite=overwrite)[0]


def _put(tmp: Path, path: Path, *, overwrite: bool) -> None:
    """Move ``tmp`` to ``path``: replacing it with ``overwrite``; else by a hard link, which
    fails if a file of that name appeared since the check (another process), where a rename
    would replace it (a file system without hard links takes the checked rename)."""
    if overwrite:
        os.replace(tmp, path)
        return
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise
    except OSError:  # no hard links here (some FUSE and network file systems)
        if path.exists():
            raise FileExistsError(path) from None
        os.replace(tmp, path)
        return
    tmp.unlink()


def write_files_atomically(files, *, overwrite: bool) -> list[Path]:
    """Write the ``(path, data)`` pairs of one command as :func:`write_file_atomically`
    does, all or none: every file into its temporary first, then the renames (with signals
    deferred), so a failed write (a full disk, a missing folder) leaves none of them.

    Raises
    ------
    OutputError
        As :func:`write_file_atomically`, for the first file that cannot be written.
    """
    paths = [Path(p) for p, _ in files]
    for path in paths:
        _check_destination(path, overwrite)
    temporaries: list[Path] = []
    try:
        for path, (_, data) in zip(paths, files):
            tmp = path.parent / f".{path.name}{_TMP_TAG}{uuid.uuid4().hex[:12]}{_TMP_SUFFIX}"
            try:
                fh = open(tmp, "xb")
            except OSError as exc:
                raise OutputError(
                    f"cannot write {str(path)!r}: {exc.strerror or exc}; nothing was written"
                ) from None
            temporaries.append(tmp)
            try:
                with fh:
                    fh.write(data)
                    fh.flush()
                    os.fsync(fh.fileno())
            except OSError as exc:
                raise OutputError(
                    f"cannot write {str(path)!r}: {exc.strerror or exc}; nothing was written"
                ) from None
        raise_pending_signal()
        with signals_deferred():
            for tmp, path in zip(temporaries, paths):
                try:
                    _put(tmp, path, overwrite=overwrite)
                except FileExistsError:
                    raise OutputError(
                        f"output file {str(path)!r} exists (written meanwhile by another "
                        "process); pass --overwrite to replace it"
                    ) from None
                except OSError as exc:
                    raise OutputError(
                        f"cannot write {str(path)!r}: {exc.strerror or exc}"
                    ) from None
    except BaseException:  # also Ctrl-C, SIGTERM: no temporary file left behind
        for tmp in temporaries:
            with contextlib.suppress(OSError):
                tmp.unlink()
        raise
    return paths


# ---------------------------------------------------------------------------- owners


def _process_start(pid: int) -> str | None:
    """Start time of a process in clock ticks since boot (Linux), to tell a reused pid."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return stat.rsplit(")", 1)[1].split()[19]


def _owner() -> dict:
    pid = os.getpid()
    return {
        "host": socket.gethostname(),
        "pid": pid,
        "process_start": _process_start(pid),
        "started_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
    }


def _owner_gone(owner: dict) -> bool:
    """True when the owner ran on this host and its process no longer exists."""
    if owner.get("host") != socket.gethostname() or not isinstance(owner.get("pid"), int):
        return False
    pid = owner["pid"]
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        pass  # a process of another user: alive
    start = owner.get("process_start")
    return start is not None and _process_start(pid) not in (None, start)


def _read_marker(folder: Path) -> dict | None:
    try:
        data = json.loads((folder / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("tool") != "spinestab":
        return None
    return data


def _write_marker(folder: Path, data: dict) -> None:
    (folder / MARKER).write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")


def remove_stale_temporaries(parent: Path) -> list[Path]:
    """Remove the temporary folders in ``parent`` left by spinestab runs that were killed
    (owner process on this host gone), and the replaced results whose removal was cut;
    returns what was removed."""
    removed: list[Path] = []
    try:
        entries = list(parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        name = entry.name
        if not (name.startswith(".") and _TMP_TAG in name and name.endswith(_TMP_SUFFIX)):
            continue
        if not entry.is_dir() or entry.is_symlink():
            continue
        marker = _read_marker(entry)
        if marker is None or marker.get("state") != "writing":
            continue
        if _owner_gone(marker.get("owner", {})):
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry)
    # A replaced result renamed aside (``.<name>.spinestab-<run id>.old``) exists only while
    # a run publishes into this folder, under its lock: one found with the lock held here
    # is what a killed or interrupted removal left.
    aside = [
        e
        for e in entries
        if e.name.startswith(".")
        and _TMP_TAG in e.name
        and e.name.endswith(_OLD_SUFFIX)
        and e.is_dir()
        and not e.is_symlink()
        and _read_marker(e) is not None
    ]
    if aside:
        with _locked(parent):
            for entry in aside:
                if entry.exists():
                    shutil.rmtree(entry, ignore_errors=True)
                    removed.append(entry)
    return removed


# ---------------------------------------------------------------------------- checks


def _listing(folder: Path) -> set[str]:
    """Every file and folder below ``folder``, as relative POSIX paths."""
    out = set()
    for root, dirs, files in os.walk(folder):
        rel = Path(root).relative_to(folder)
        for name in dirs + files:
            out.add((rel / name).as_posix())
    return out


def _stamp(path: Path) -> list[int]:
    """Size and modification time [ns] of a file: what an edit in place changes (a rename
    into place keeps them). A stat, where hashing the 71 MB of a reproduce folder took
    0.6 s."""
    st = path.stat()
    return [st.st_size, st.st_mtime_ns]


def _stamps(folder: Path, names) -> dict[str, list[int]]:
    """:func:`_stamp` of each regular file among ``names`` (relative to ``folder``): the
    marker keeps them so that a file the user edited in place is not replaced unseen."""
    return {
        name: _stamp(folder / name)
        for name in names
        if (folder / name).is_file() and not (folder / name).is_symlink()
    }


def _named(paths) -> str:
    paths = sorted(paths)
    more = f" and {len(paths) - _NAMED} more" if len(paths) > _NAMED else ""
    return ", ".join(paths[:_NAMED]) + more


def _identity(out: Path, *, overwrite: bool) -> str | None:
    """What ``out`` is now: None when absent or an empty folder, else the run id of the
    spinestab result folder there. Raises :class:`InputError` when it cannot be replaced."""
    if not out.exists() and not out.is_symlink():
        return None
    if out.is_symlink():
        # Publishing renames a folder onto the name, which would replace the link itself.
        target = os.path.realpath(out)
        raise InputError(
            f"output path {str(out)!r} is a symbolic link (to {target!r}); spinestab puts "
            "the results' folder in place by renaming it onto that name, which would replace "
            "the link: give the folder the link points to, or another --out"
        )
    if not out.is_dir():
        raise InputError(
            f"output path {str(out)!r} exists and is not a folder; spinestab writes a "
            "folder of results there: choose another --out"
        )
    try:
        content = _listing(out)
    except OSError as exc:
        raise InputError(f"cannot read the output folder {str(out)!r}: {exc.strerror}") from None
    if not content:
        return None
    marker = _read_marker(out)
    if marker is None and STUDY_MARKER in content:
        raise InputError(
            f"output folder {str(out)!r} holds a study of `spinestab study`; this command's "
            "results never replace one (`spinestab study --overwrite` does): choose another "
            "--out"
        )
    if marker is None:
        raise InputError(
            f"output folder {str(out)!r} exists and was not written by spinestab (it holds "
            f"{_named(content)}); spinestab never replaces it: choose another --out"
        )
    if not overwrite:
        raise InputError(
            f"output folder {str(out)!r} already exists (use --overwrite to replace it)"
        )
    written = set(marker.get("files", ())) | {MARKER}
    foreign = content - written
    if foreign:
        raise InputError(
            f"output folder {str(out)!r} holds files spinestab did not write "
            f"({_named(foreign)}); nothing was changed: move them, or choose another --out"
        )
    recorded = marker.get("stamps")
    if isinstance(recorded, dict):  # folders written before the stamps were kept: none
        try:
            changed = [
                name
                for name, stamp in recorded.items()
                if (out / name).is_file() and _stamp(out / name) != stamp
            ]
        except OSError as exc:
            raise InputError(
                f"cannot read the output folder {str(out)!r}: {exc.strerror}"
            ) from None
        if changed:
            raise InputError(
                f"output folder {str(out)!r} holds files changed since spinestab wrote them "
                f"({_named(changed)}); nothing was changed: move them, or choose another --out"
            )
    return str(marker.get("run_id"))


def check_output_name(out: Path) -> None:
    """Reject names that resolve to the current folder, one of its parents, or a root."""
    if out.name in ("", ".", ".."):
        raise InputError(
            f"output folder {str(out)!r}: the name must name a new folder, not "
            f"{out.name or str(out)!r}"
        )
    resolved = out.resolve()
    cwd = Path.cwd().resolve()
    if resolved == cwd or resolved in cwd.parents or resolved == Path(resolved.anchor):
        raise InputError(
            f"output folder {str(out)!r} is the current folder or one of its parents; "
            "choose a new folder"
        )
    _check_name_length(out)


#: Bytes that the temporary and replaced folders' names add to the result's name:
#: ``.<name>.spinestab-<pid>-<12 hex>.tmp`` (``.old``), with room for a 10-digit pid.
_NAME_EXTRA = len(f".{_TMP_TAG}{'0' * 10}-{'0' * 12}{_TMP_SUFFIX}")


def _check_name_length(out: Path) -> None:
    """Refuse a name whose temporary sibling the file system cannot hold (it would fail only
    when the results are written, after the computation)."""
    existing = out.parent
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    try:
        name_max = os.pathconf(existing, "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = 255  # the common limit (ext4, xfs, btrfs, tmpfs, NTFS)
    length = len(os.fsencode(out.name))
    if length + _NAME_EXTRA > name_max:
        raise InputError(
            f"output folder name {out.name[:40]!r}... is {length} bytes long; spinestab "
            f"writes the results beside it in a temporary folder whose name is "
            f"{_NAME_EXTRA} bytes longer, and this file system allows {name_max}: choose a "
            f"name of at most {name_max - _NAME_EXTRA} bytes"
        )


# Signals whose exception may have been lost: Python runs a signal's handler in whatever the
# main thread is executing, and an exception raised inside a finalizer or a weakref callback
# is printed ("Exception ignored in ...") and dropped, so the run would go on and publish.
# The command's handlers note each signal here (:func:`note_signal`); publishing raises one
# that is still pending (:func:`raise_pending_signal`), so an interrupted run publishes
# nothing whichever code the signal met.
_pending: list[int] = []


def note_signal(signum: int) -> None:
    """Record that ``signum`` arrived (called by a command's signal handler)."""
    _pending.append(signum)


def clear_signals() -> None:
    """Forget the recorded signals (their exception was handled) and the folders published
    so far (a command starts)."""
    _pending.clear()
    _published.clear()


#: Result folders published by this command so far (:func:`published`).
_published: list[Path] = []


def _note_published(out: Path) -> None:
    """Record ``out`` unless it was published inside another run's temporary folder (a
    stage of ``reproduce``: not yet the user's)."""
    parts = Path(os.path.abspath(out)).parent.parts
    if not any(p.startswith(".") and _TMP_TAG in p and p.endswith(_TMP_SUFFIX) for p in parts):
        _published.append(out)


def published() -> tuple[Path, ...]:
    """The result folders this command has published (an interrupt after one is not "no
    results were published")."""
    return tuple(_published)


def raise_pending_signal() -> None:
    """Deliver again a recorded signal whose exception was lost (to its current handler,
    which raises it here), before anything is published."""
    if _pending and threading.current_thread() is threading.main_thread():
        try:
            signal.raise_signal(_pending[0])
        finally:
            _pending.clear()  # raised here, in plain code: it reaches the command


@contextlib.contextmanager
def signals_deferred() -> Iterator[None]:
    """SIGINT and SIGTERM that arrive during the block are held and raised again when it
    ends (to their own handlers, as if they had come then): for a write that must not be
    cut in half (the swap of a published folder, a study's batch)."""
    if threading.current_thread() is not threading.main_thread():
        yield  # only the main thread can set handlers (and receives the signals)
        return
    held: list[int] = []
    previous = {
        sig: signal.signal(sig, lambda signum, frame: held.append(signum))
        for sig in (signal.SIGINT, signal.SIGTERM)
    }
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        for signum in held:
            signal.raise_signal(signum)


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    """An exclusive advisory lock on a folder (every spinestab run publishing into it)."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _make_parents(parent: Path) -> list[Path]:
    """Create the missing parents of the output folder; returns those created, deepest last."""
    missing = []
    p = parent
    while not p.exists():
        missing.append(p)
        p = p.parent
    created: list[Path] = []
    for p in reversed(missing):
        try:
            p.mkdir()
        except FileExistsError:
            continue
        except OSError as exc:
            _remove_empty(created)
            raise OutputError(
                f"cannot create the output folder's parent {str(p)!r}: {exc.strerror or exc}"
            ) from None
        created.append(p)
    return created


def _remove_empty(created: list[Path]) -> None:
    for p in reversed(created):
        with contextlib.suppress(OSError):
            p.rmdir()


def _mb(n: float) -> str:
    return f"{n / 1e6:.1f} MB"


def check_output(
    out_dir: str | os.PathLike, *, overwrite: bool = False, need_bytes: int = 0
) -> None:
    """Everything :func:`atomic_directory` checks at its claim, without creating anything:
    call it before a long computation so that a bad output location fails first.

    Raises the same errors as :func:`atomic_directory`.
    """
    out = Path(out_dir)
    check_output_name(out)
    _identity(out, overwrite=overwrite)
    existing = out.parent
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise InputError(f"output folder {str(out)!r}: {str(existing)!r} is a file, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        reason = "read-only file system" if _read_only(existing) else "permission denied"
        raise OutputError(
            f"cannot write the output folder {str(out)!r}: {reason} (in "
            f"{str(existing.resolve())!r})"
        )
    free = shutil.disk_usage(existing).free
    if need_bytes > free:
        raise OutputError(
            f"not enough free space for the output folder {str(out)!r}: about "
            f"{_mb(need_bytes)} needed, {_mb(free)} free"
        )


def _read_only(folder: Path) -> bool:
    try:
        return bool(os.statvfs(folder).f_flag & os.ST_RDONLY)
    except OSError:
        return False


# ---------------------------------------------------------------------------- the folder


@contextmanager
def atomic_directory(
    out_dir: str | os.PathLike, *, overwrite: bool = False, need_bytes: int = 0
) -> Iterator[Path]:
    """Claim ``out_dir``, yield a private temporary folder to write into, publish it on
    success (see the module docstring).

    Parameters
    ----------
    out_dir : the result folder to create.
    overwrite : replace an existing result folder that spinestab wrote (and that holds
        nothing else); any other existing folder is never replaced.
    need_bytes : free space the results need [bytes]; less free space fails at once.

    Raises
    ------
    InputError
        A name that resolves to the current folder or a parent, a file in the way, an
        existing folder without ``overwrite``, or one spinestab did not write.
    OutputError
        The location is not writable, has too little space, writing failed, or another run
        published ``out_dir`` first. Nothing is left behind in any of these cases.
    """
    out = Path(out_dir)
    check_output_name(out)
    expected = _identity(out, overwrite=overwrite)
    parent = out.parent
    created = _make_parents(parent)
    remove_stale_temporaries(parent)
    run_id = f"{os.getpid()}-{uuid.uuid4().hex[:12]}"
    tmp = parent / f".{out.name}{_TMP_TAG}{run_id}{_TMP_SUFFIX}"
    try:
        tmp.mkdir()  # mode 0o777 less the umask
        marker = {
            "tool": "spinestab",
            "format_version": FORMAT_VERSION,
            "run_id": run_id,
            "state": "writing",
            "owner": _owner(),
        }
        _write_marker(tmp, marker)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_empty(created)
        raise OutputError(
            f"cannot write the output folder {str(out)!r}: {exc.strerror or exc} "
            f"(in {str(parent.resolve())!r})"
        ) from None
    free = shutil.disk_usage(parent).free
    if need_bytes > free:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_empty(created)
        raise OutputError(
            f"not enough free space for the output folder {str(out)!r}: about "
            f"{_mb(need_bytes)} needed, {_mb(free)} free"
        )
    try:
        yield tmp
        raise_pending_signal()  # one whose exception was lost on the way: nothing published
        files = sorted(_listing(tmp) - {MARKER})
        marker.update(state="complete", files=files, stamps=_stamps(tmp, files))
        _write_marker(tmp, marker)
        _publish(tmp, out, expected)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_empty(created)
        inside = exc.filename is not None and str(exc.filename).startswith(str(tmp))
        if not inside and exc.errno not in (errno.ENOSPC, errno.EDQUOT, errno.EROFS):
            raise
        left = (
            ""
            if not tmp.exists()
            else f" (its temporary folder {str(tmp)!r} could not be removed there: remove it "
            "once the location is writable again; the next run into it does)"
        )
        raise OutputError(
            f"writing the output folder {str(out)!r} failed: {exc.strerror or exc}; "
            f"nothing was written{left}"
        ) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        _remove_empty(created)
        raise


def _remove_tree(folder: Path) -> list[str]:
    """``shutil.rmtree`` that goes on past what it cannot remove and returns it."""
    failed: list[str] = []

    def note(_function, path, exc) -> None:
        error = exc[1] if isinstance(exc, tuple) else exc  # onerror gets exc_info (3.11)
        failed.append(f"{path}: {getattr(error, 'strerror', None) or error}")

    if sys.version_info >= (3, 12):
        shutil.rmtree(folder, onexc=note)
    else:
        shutil.rmtree(folder, onerror=note)
    return failed


def _publish(tmp: Path, out: Path, expected: str | None) -> None:
    with _locked(out.parent):
        taken = OutputError(
            f"output folder {str(out)!r} was written by another run while this one was "
            "computing; this run's results were not written"
        )
        try:
            now = _identity(out, overwrite=True)
        except InputError:
            raise taken from None
        if now != expected:
            raise taken
        if now is None:
            mode = None
            if out.is_dir():
                # Empty: nothing of anyone's is lost; its permissions (a private folder the
                # user made for the results) are kept.
                mode = stat.S_IMODE(out.stat().st_mode)
                out.rmdir()
            os.rename(tmp, out)
            if mode is not None:
                os.chmod(out, mode)
            _note_published(out)
            return
        aside = out.parent / f".{out.name}{_TMP_TAG}{now}{_OLD_SUFFIX}"
        # The swap is two renames: Ctrl-C or SIGTERM between them would leave the old folder
        # aside and no result in place, so they wait until it is done; a failed second
        # rename puts the old folder back.
        with signals_deferred():
            os.rename(out, aside)
            try:
                os.rename(tmp, out)
            except BaseException:
                os.rename(aside, out)
                raise
            _note_published(out)
        failed = _remove_tree(aside)
        if failed:  # e.g. a folder the user made read-only: said, not left in silence
            warnings.warn(
                f"{str(out)!r} was replaced, but the old folder renamed aside could not be "
                f"removed ({failed[0]}); remove {str(aside)!r} yourself",
                SpinestabWarning,
                stacklevel=2,
            )
