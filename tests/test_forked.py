"""Jobs in forked children (``spinestab.forked``): real forks, a real signal, and the same
figure files as drawn in turn."""

from __future__ import annotations

import os
import signal
import threading
import time
from pathlib import Path

import pytest

from spinestab import forked, plot
from spinestab.scenario.document import load_scenario
from spinestab.study.results import stability_analysis
from spinestab.study.run import run_scenario

pytestmark = pytest.mark.skipif(
    "fork" not in __import__("multiprocessing").get_all_start_methods(), reason="needs fork"
)


def _write_pid(path: Path) -> None:
    path.write_text(str(os.getpid()))


def _fail() -> None:
    raise ValueError("no such figure")


def test_jobs_run_in_children_and_failures_come_back_as_one_line(tmp_path):
    jobs = [lambda i=i: _write_pid(tmp_path / f"{i}.txt") for i in range(5)]
    out = forked.run_forked([*jobs[:2], _fail, *jobs[2:]], processes=2)
    assert out[:2] == ["", ""] and out[3:] == ["", "", ""]
    assert out[2].startswith("ValueError: no such figure (at test_forked.py:")
    pids = {int((tmp_path / f"{i}.txt").read_text()) for i in range(5)}
    assert os.getpid() not in pids and len(pids) == 5  # a child per job


def test_one_process_runs_the_jobs_here_and_raises_as_raised(tmp_path):
    assert forked.run_forked([lambda: _write_pid(tmp_path / "a.txt")], processes=4) == [""]
    assert int((tmp_path / "a.txt").read_text()) == os.getpid()  # a single job: here
    with pytest.raises(ValueError, match="no such figure"):
        forked.run_forked([_fail, _fail], processes=1)


def test_an_interruption_ends_the_children_before_it_propagates(tmp_path):
    """SIGINT while waiting: the children are terminated and joined, none writes after."""

    def slow(i: int) -> None:
        (tmp_path / f"started{i}").write_text(str(os.getpid()))
        time.sleep(30.0)
        (tmp_path / f"late{i}").write_text("")

    main = threading.get_ident()

    def interrupt() -> None:
        end = time.monotonic() + 30.0
        while len(list(tmp_path.glob("started*"))) < 2 and time.monotonic() < end:
            time.sleep(0.02)
        signal.pthread_kill(main, signal.SIGINT)

    threading.Thread(target=interrupt, daemon=True).start()
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        forked.run_forked([lambda i=i: slow(i) for i in range(4)], processes=2)
    assert time.monotonic() - t0 < 20.0
    pids = [int(p.read_text()) for p in tmp_path.glob("started*")]
    assert len(pids) == 2  # the other two never started
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert not list(tmp_path.glob("late*"))


def test_a_child_dies_of_the_parents_sigterm_without_running_its_handler(tmp_path):
    """The children do not run the parent's SIGTERM handler (the command's, which raises):
    a child ended by the parent dies of the signal at once. It raised the command's
    exception there, and one raised while the child reported a failure (a second figure
    hitting the same full disk) was printed by multiprocessing as a traceback after the
    command's one-line error."""

    class Stop(BaseException):
        pass

    def raising(signum, frame):
        raise Stop

    def slow() -> None:
        (tmp_path / "started").write_text(str(os.getpid()))
        try:
            time.sleep(30.0)
        except BaseException as exc:
            (tmp_path / "handled").write_text(type(exc).__name__)

    def fail_once_started() -> None:
        end = time.monotonic() + 30.0
        while not (tmp_path / "started").exists() and time.monotonic() < end:
            time.sleep(0.02)
        _fail()

    previous = signal.signal(signal.SIGTERM, raising)
    try:
        with pytest.raises(RuntimeError, match="no such figure"):
            list(forked.map_forked([slow, fail_once_started], processes=2))
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert (tmp_path / "started").exists() and not (tmp_path / "handled").exists()


def test_a_child_leaves_ctrl_c_to_its_parent(tmp_path):
    """Ctrl-C reaches the whole process group; a child ignores it and goes on until the
    parent, which handles it, ends the children."""

    def job() -> None:
        os.kill(os.getpid(), signal.SIGINT)  # as the terminal's Ctrl-C reaches the child
        (tmp_path / f"went-on{os.getpid()}").write_text("")

    assert forked.run_forked([job, job], processes=2) == ["", ""]
    assert len(list(tmp_path.glob("went-on*"))) == 2


def _pid_and_data(i: int):
    import numpy as np

    return os.getpid(), np.full(20000, float(i))  # 160 kB: more than a pipe's buffer


def _write_to_a_full_disk(path: Path) -> None:
    import errno

    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))


def test_a_file_system_error_in_a_child_is_raised_here_as_raised_there(tmp_path):
    """A full disk in a child comes back as the OSError it was (errno, message, file), as a
    job run here would raise it, so that the output folder's handling reports it (a
    RuntimeError made the CLI call a full disk while figures were drawn an internal
    error)."""
    import errno

    jobs = [lambda: _write_pid(tmp_path / "a"), lambda: _write_to_a_full_disk(tmp_path / "b")]
    for call in (lambda: forked.run_forked(jobs, 2), lambda: list(forked.map_forked(jobs, 2))):
        with pytest.raises(OSError) as err:
            call()
        assert err.value.errno == errno.ENOSPC and err.value.filename == str(tmp_path / "b")
        assert err.value.strerror == os.strerror(errno.ENOSPC)


def test_values_come_back_from_children_whatever_their_size():
    got = dict(forked.map_forked([lambda i=i: _pid_and_data(i) for i in range(5)], processes=2))
    assert sorted(got) == list(range(5))
    assert all(value[1].size == 20000 and value[1][0] == i for i, value in got.items())
    pids = {value[0] for value in got.values()}
    assert os.getpid() not in pids and len(pids) == 5
    here = list(forked.map_forked([lambda i=i: _pid_and_data(i) for i in range(3)], processes=1))
    assert [i for i, _ in here] == [0, 1, 2] and {v[0] for _, v in here} == {os.getpid()}


def test_a_job_that_fails_in_a_child_raises_here_and_ends_the_others(tmp_path):
    def slow() -> None:
        (tmp_path / f"started{os.getpid()}").write_text("")
        time.sleep(30.0)

    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match=r"job 1: ValueError: no such figure"):
        for _ in forked.map_forked([slow, _fail, slow], processes=2):
            pass
    assert time.monotonic() - t0 < 20.0
    for path in tmp_path.glob("started*"):
        with pytest.raises(ProcessLookupError):
            os.kill(int(path.name[len("started") :]), 0)

    def dies() -> None:
        os._exit(3)

    with pytest.raises(RuntimeError, match="exited with code 3"):
        list(forked.map_forked([dies, dies], processes=2))


def test_figures_drawn_side_by_side_are_the_files_drawn_in_turn(tmp_path):
    scenario = load_scenario("case3")  # plain and constrained feed-forward, forward runs
    run = run_scenario(scenario)
    analysis = stability_analysis(run.result, scenario.analysis.stiffness_model())
    paths = {}
    for processes in (1, 2):
        folder = tmp_path / f"p{processes}"
        paths[processes] = plot.save_figures(
            run.result, folder, analysis=analysis, forward=run.forward, processes=processes
        )
    assert [p.name for p in paths[1]] == [p.name for p in paths[2]]
    assert len(paths[1]) >= 8
    for a, b in zip(paths[1], paths[2]):
        assert a.read_bytes() == b.read_bytes(), a.name


def test_a_figure_that_fails_in_a_child_is_named(tmp_path, monkeypatch):
    scenario = load_scenario("case1")
    run = run_scenario(scenario)

    def broken(result):
        raise ValueError("bad data")

    monkeypatch.setitem(plot.FIGURES, "force", broken)
    with pytest.raises(RuntimeError, match=r"figures not drawn: force\.png: ValueError: bad data"):
        plot.save_figures(run.result, tmp_path / "f", processes=2)
