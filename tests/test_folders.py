"""Result folders: claimed before work, published atomically and exclusively, never replacing
what spinestab did not write (spinestab.io.folders)."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from conftest import drop_in_weakref_callback, tree
from spinestab.errors import InputError, OutputError
from spinestab.io.folders import (
    MARKER,
    atomic_directory,
    check_output,
    remove_stale_temporaries,
)


def publish(out: Path, files=("a.csv",), **kw) -> Path:
    with atomic_directory(out, **kw) as tmp:
        for name in files:
            (tmp / name).parent.mkdir(parents=True, exist_ok=True)
            (tmp / name).write_text(f"{name} of run\n")
    return out


def user_folder(parent: Path) -> Path:
    out = parent / "results"
    (out / "thesis").mkdir(parents=True)
    (out / "notes.txt").write_text("my notes")
    (out / "thesis" / "chapter1.tex").write_text("\\chapter{One}")
    return out


def test_a_published_folder_carries_its_marker_and_nothing_hidden(tmp_path):
    out = publish(tmp_path / "run", files=("a.csv", "sub/b.csv"))
    marker = json.loads((out / MARKER).read_text())
    assert marker["tool"] == "spinestab" and marker["state"] == "complete"
    assert marker["files"] == ["a.csv", "sub", "sub/b.csv"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_overwrite_replaces_a_folder_spinestab_wrote(tmp_path):
    out = publish(tmp_path / "run", files=("old.csv",))
    with pytest.raises(InputError, match="already exists \\(use --overwrite"):
        publish(out)
    publish(out, files=("new.csv",), overwrite=True)
    assert sorted(tree(out)) == [MARKER, "new.csv"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


@pytest.mark.parametrize("overwrite", [False, True])
def test_a_users_folder_is_never_replaced(tmp_path, overwrite):
    out = user_folder(tmp_path)
    before = tree(out)
    with pytest.raises(InputError, match="was not written by spinestab.*notes.txt"):
        publish(out, overwrite=overwrite)
    assert tree(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["results"]


def test_a_user_file_added_to_a_result_folder_blocks_overwrite(tmp_path):
    out = publish(tmp_path / "run")
    (out / "my-analysis.ipynb").write_text("{}")
    before = tree(out)
    with pytest.raises(InputError, match="did not write \\(my-analysis.ipynb\\)"):
        publish(out, overwrite=True)
    assert tree(out) == before


def test_a_fake_marker_does_not_cover_other_files(tmp_path):
    out = user_folder(tmp_path)
    (out / MARKER).write_text(json.dumps({"tool": "spinestab", "files": ["notes.txt"]}))
    before = tree(out)
    with pytest.raises(InputError, match="thesis"):
        publish(out, overwrite=True)
    assert tree(out) == before


def test_fixed_backup_names_of_users_are_untouched(tmp_path):
    out = publish(tmp_path / "run")
    for name in (".run.old", ".run.tmp", ".run.spinestab-old"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "keep").write_text(name)
    publish(out, overwrite=True)
    for name in (".run.old", ".run.tmp", ".run.spinestab-old"):
        assert (tmp_path / name / "keep").read_text() == name


def test_an_empty_folder_is_free(tmp_path):
    (tmp_path / "run").mkdir()
    publish(tmp_path / "run")
    assert (tmp_path / "run" / "a.csv").is_file()


@pytest.mark.parametrize("name", [".", "..", "sub/..", ""])
def test_names_that_resolve_to_here_or_a_parent_are_rejected(tmp_path, monkeypatch, name):
    (tmp_path / "sub").mkdir()
    (tmp_path / "here.txt").write_text("mine")
    monkeypatch.chdir(tmp_path)
    before = tree(tmp_path)
    with pytest.raises(InputError, match="output folder"):
        publish(Path(name), overwrite=True)
    assert tree(tmp_path) == before


def test_the_current_folder_by_its_full_path_is_rejected(tmp_path, monkeypatch):
    (tmp_path / "work").mkdir()
    monkeypatch.chdir(tmp_path / "work")
    with pytest.raises(InputError, match="current folder or one of its parents"):
        publish(tmp_path / "work", overwrite=True)
    with pytest.raises(InputError, match="current folder or one of its parents"):
        publish(tmp_path, overwrite=True)


def test_a_name_too_long_for_the_temporary_folder_fails_before_work(tmp_path):
    """The results are written beside the folder under a longer temporary name: a name the
    file system could hold but not that one is refused by the up-front check, and the
    longest accepted name publishes (replacement included)."""
    name_max = os.pathconf(tmp_path, "PC_NAME_MAX")
    extra = len(".x.spinestab-0000000000-000000000000.tmp") - 1
    too_long = tmp_path / ("x" * (name_max - extra + 1))
    for check in (lambda: check_output(too_long), lambda: publish(too_long)):
        with pytest.raises(InputError, match=f"at most {name_max - extra} bytes"):
            check()
    assert tree(tmp_path) == {}
    longest = tmp_path / ("y" * (name_max - extra))
    publish(longest)
    publish(longest, overwrite=True)
    assert (longest / "a.csv").read_text() == "a.csv of run\n"
    assert [p.name for p in tmp_path.iterdir()] == [longest.name]


def test_a_file_in_the_way_is_named_without_suggesting_overwrite(tmp_path):
    (tmp_path / "run").write_text("a file")
    with pytest.raises(InputError, match="exists and is not a folder") as err:
        publish(tmp_path / "run", overwrite=True)
    assert "--overwrite" not in str(err.value)
    assert (tmp_path / "run").read_text() == "a file"


@pytest.mark.parametrize("target", ["folder", "nowhere"])
def test_a_symbolic_link_as_the_output_is_named_as_one(tmp_path, target):
    """A link (to an empty folder, or dangling) is refused as a link, with where it points:
    publishing renames onto the name, which would replace the link (it said 'exists and is
    not a folder')."""
    if target == "folder":
        (tmp_path / target).mkdir()
    link = tmp_path / "out"
    link.symlink_to(target)
    for call in (lambda: check_output(link), lambda: publish(link, overwrite=True)):
        where = os.path.realpath(tmp_path / target)
        with pytest.raises(InputError, match=f"is a symbolic link \\(to '{where}'\\)"):
            call()
    assert link.is_symlink() and os.readlink(link) == target
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted({"out", target} - {"nowhere"})


def test_a_failure_inside_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError), atomic_directory(tmp_path / "a" / "b" / "run") as tmp:
        (tmp / "half.csv").write_text("1,2")
        raise RuntimeError("solver blew up")
    assert list(tmp_path.iterdir()) == []  # the parents it created are gone too


def test_a_failure_inside_keeps_the_old_result(tmp_path):
    out = publish(tmp_path / "run", files=("old.csv",))
    before = tree(out)
    with pytest.raises(KeyboardInterrupt), atomic_directory(out, overwrite=True) as tmp:
        (tmp / "new.csv").write_text("x")
        raise KeyboardInterrupt
    assert tree(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_of_two_runs_into_one_folder_exactly_one_wins(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(OutputError, match="written by another run"):
        with atomic_directory(out) as first:
            (first / "first.csv").write_text("1")
            with atomic_directory(out) as second:  # starts while the first computes
                (second / "second.csv").write_text("2")
    assert sorted(tree(out)) == [MARKER, "second.csv"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_an_overwrite_loses_to_a_run_that_published_meanwhile(tmp_path):
    out = publish(tmp_path / "run", files=("old.csv",))
    with pytest.raises(OutputError, match="another run"):
        with atomic_directory(out, overwrite=True) as slow:
            (slow / "slow.csv").write_text("1")
            publish(out, files=("fast.csv",), overwrite=True)
    assert sorted(tree(out)) == [MARKER, "fast.csv"]


def test_permissions_follow_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        out = publish(tmp_path / "run")
    finally:
        os.umask(old)
    assert stat.S_IMODE(out.stat().st_mode) == 0o755
    assert stat.S_IMODE((out / "a.csv").stat().st_mode) == 0o644


def test_not_enough_space_fails_before_work(tmp_path):
    with pytest.raises(OutputError, match="not enough free space"):
        check_output(tmp_path / "run", need_bytes=10**18)
    with pytest.raises(OutputError, match="not enough free space"):
        with atomic_directory(tmp_path / "run", need_bytes=10**18):
            pytest.fail("the block must not run")
    assert list(tmp_path.iterdir()) == []


KILLED = textwrap.dedent(
    """
    import os, sys
    from spinestab.io.folders import atomic_directory
    with atomic_directory(sys.argv[1]) as tmp:
        (tmp / "half.csv").write_text("1")
        print(tmp, flush=True)
        os.kill(os.getpid(), 9)
    """
)


def test_the_temporary_folder_of_a_killed_run_is_removed_by_the_next(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-c", KILLED, str(out)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == -9
    left = Path(proc.stdout.strip())
    assert left.is_dir() and left.parent == tmp_path and left.name.startswith(".run.")
    owner = json.loads((left / MARKER).read_text())["owner"]
    assert {"host", "pid", "process_start", "started_utc"} <= set(owner)
    assert not out.exists()
    publish(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_a_live_runs_temporary_folder_is_left_alone(tmp_path):
    out = tmp_path / "run"
    with atomic_directory(out) as tmp:
        assert remove_stale_temporaries(tmp_path) == []
        assert tmp.is_dir()
        publish(tmp_path / "other")  # a second run into the same parent
        assert tmp.is_dir()


def test_a_failed_swap_puts_the_old_result_back(tmp_path, monkeypatch):
    import spinestab.io.folders as folders

    out = publish(tmp_path / "run", files=("old.csv",))
    before = tree(out)
    real_rename = os.rename
    calls = []

    def rename(src, dst):
        calls.append((Path(src).name, Path(dst).name))
        if len(calls) == 2:  # the new folder into place
            raise OSError(5, "Input/output error", str(src))
        real_rename(src, dst)

    monkeypatch.setattr(folders.os, "rename", rename)
    with pytest.raises(OutputError, match="Input/output error; nothing was written"):
        publish(out, files=("new.csv",), overwrite=True)
    monkeypatch.setattr(folders.os, "rename", real_rename)
    assert tree(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_signals_wait_for_the_swap(tmp_path):
    import signal

    import spinestab.io.folders as folders

    got = []
    previous = signal.signal(signal.SIGTERM, lambda *_: got.append("delivered"))
    try:
        with folders.signals_deferred():
            os.kill(os.getpid(), signal.SIGTERM)
            got.append("still swapping")
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert got == ["still swapping", "delivered"]


def test_tables_written_in_blocks_are_the_bytes_of_one_savetxt(tmp_path, monkeypatch):
    import numpy as np

    from spinestab.io import folders

    monkeypatch.setattr(folders, "TABLE_ROWS_PER_BLOCK", 7)  # 30 rows: 5 blocks, ragged
    rng = np.random.default_rng(3)
    cols = {"time_s": np.arange(30) / 1000, "a": rng.normal(size=30), "b": -rng.random(30)}
    folders.write_table(tmp_path / "blocks.csv", cols, fmt="%.17g")
    data = np.column_stack(list(cols.values()))
    np.savetxt(
        tmp_path / "one.csv", data, delimiter=",", header="time_s,a,b", comments="", fmt="%.17g"
    )
    assert (tmp_path / "blocks.csv").read_bytes() == (tmp_path / "one.csv").read_bytes()
    folders.write_table(tmp_path / "empty.csv", {"x": np.zeros(0)})
    assert (tmp_path / "empty.csv").read_text() == "x\n"


def test_a_signal_whose_exception_python_dropped_still_stops_the_publish(tmp_path, monkeypatch):
    # A signal's handler runs in whatever the main thread executes: in a weakref callback or
    # a finalizer, the exception it raises is printed ("Exception ignored in ...") and
    # dropped, and the run goes on. The command's handler notes the signal first, and
    # publishing raises it again: an interrupted run publishes nothing (seen once in a real
    # run: a SIGINT met a WeakSet's callback and the run exited 0).
    import signal

    import spinestab.io.folders as folders
    from spinestab import cli

    dropped: list[type] = []  # Python's own hook prints them; pytest's would raise them
    monkeypatch.setattr(sys, "unraisablehook", lambda u: dropped.append(u.exc_type))

    def lost_interrupt() -> None:
        # the callback raises KeyboardInterrupt; Python drops it
        drop_in_weakref_callback(lambda r: cli._on_signal(signal.SIGINT, None))
        assert dropped.pop() is KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, cli._on_signal)
    folders.clear_signals()
    try:
        out = tmp_path / "run"
        with pytest.raises(KeyboardInterrupt):
            with folders.atomic_directory(out) as tmp:
                (tmp / "a.csv").write_text("1\n")
                lost_interrupt()
                (tmp / "b.csv").write_text("2\n")  # the run went on
        assert list(tmp_path.iterdir()) == []
        with pytest.raises(KeyboardInterrupt):
            lost_interrupt()
            folders.write_file_atomically(tmp_path / "model.osim", b"<x/>", overwrite=False)
        assert list(tmp_path.iterdir()) == []
        # Nothing pending: the next write goes through.
        folders.write_file_atomically(tmp_path / "model.osim", b"<x/>", overwrite=False)
        assert [p.name for p in tmp_path.iterdir()] == ["model.osim"]
    finally:
        signal.signal(signal.SIGINT, previous)
        folders.clear_signals()


def test_a_file_that_appears_after_the_check_is_not_replaced_without_overwrite(tmp_path):
    """Two commands writing the same new file: both passed the existence check and the
    second rename replaced the first's file without --overwrite. The file is now put in
    place by a hard link, which refuses a name that exists by then."""
    from spinestab.io.folders import _put

    path = tmp_path / "model.osim"
    path.write_text("the other process's", encoding="utf-8")  # appeared after the check
    tmp = tmp_path / ".model.osim.spinestab-x.tmp"
    tmp.write_text("ours", encoding="utf-8")
    with pytest.raises(FileExistsError):
        _put(tmp, path, overwrite=False)
    assert path.read_text(encoding="utf-8") == "the other process's"
    _put(tmp, path, overwrite=True)
    assert path.read_text(encoding="utf-8") == "ours" and not tmp.exists()
