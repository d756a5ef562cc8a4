"""Hostile input and faults against the command line, as a user could produce them.

Every case asserts: the exit code; one error line naming the field, row, value or the
user's path; no traceback; nothing left behind; and every file that was there before
intact byte for byte. Real subprocesses and signals are used where a signal or a second
process is the fault.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from conftest import drop_in_weakref_callback, raise_interrupt, tree
from spinestab import cli
from spinestab.io.folders import MARKER
from test_config import MODEL_HEADER, SMALL_MOTION, small_model_rows


def model_text(rows=None, header=MODEL_HEADER) -> str:
    rows = small_model_rows() if rows is None else rows
    lines = [",".join(header)] + [",".join(str(v) for v in r) for r in rows]
    return "\n".join(lines) + "\n"


def changed_row(i: int, col: int, value) -> str:
    rows = small_model_rows()
    rows[i][col] = value
    return model_text(rows)


# Columns of MODEL_HEADER: name, group, side, origin xyz, insertion xyz, pcsa, l_opt, l_slack
NAME, GROUP, SIDE, OX, OY, OZ, IX, IY, IZ, PCSA, LOPT, LSLACK = range(12)

#: (id, files to write {relative path: text or bytes}, argv, exit code, message fragment)
MODEL_CASES = [
    ("binary model", {"m.csv": b"\x89PNG\r\n\x1a\n\0\0\0"}, "NUL byte at byte 8"),
    (
        "latin-1 model",
        {"m.csv": model_text().replace("EO_l", "EO_\xe9").encode("latin-1")},
        "byte 0xe9 at byte",
    ),
    ("NUL in a name", {"m.csv": changed_row(0, NAME, "ES\0r")}, "NUL byte"),
    ("empty group", {"m.csv": changed_row(1, GROUP, "")}, "line 3, column 'group': empty group"),
    (
        "control character in a group",
        {"m.csv": changed_row(1, GROUP, "R\x07A")},
        "control character U+0007",
    ),
    ("empty name", {"m.csv": changed_row(2, NAME, " ")}, "line 4, column 'name': empty name"),
    (
        "duplicate name",
        {"m.csv": changed_row(3, NAME, small_model_rows()[0][NAME])},
        "duplicate muscle name",
    ),
    ("bad side", {"m.csv": changed_row(0, SIDE, "x")}, "column 'side': 'x' is not one of l, r"),
    (
        "not a number",
        {"m.csv": changed_row(2, OX, "abc")},
        "line 4, column 'origin_x_m': 'abc' is not a number",
    ),
    ("NaN", {"m.csv": changed_row(2, OY, "nan")}, "column 'origin_y_m': 'nan' is not finite"),
    ("infinite", {"m.csv": changed_row(2, IZ, "inf")}, "'inf' is not finite"),
    (
        "PCSA 1e300",
        {"m.csv": changed_row(0, PCSA, "1e300")},
        "column 'pcsa_cm2': '1e300' is outside the physical range (0, 200] cm^2",
    ),
    ("PCSA zero", {"m.csv": changed_row(0, PCSA, 0)}, "physical range (0, 200] cm^2"),
    (
        "coordinate 1e200",
        {"m.csv": changed_row(1, IY, "1e200")},
        "column 'insertion_y_m': '1e200' is outside the physical range [-1, 1] m",
    ),
    (
        "optimal length zero",
        {"m.csv": changed_row(1, LOPT, 0)},
        "column 'optimal_length_m': '0' is outside the physical range [0.005, 1.5] m",
    ),
    ("slack length 5 m", {"m.csv": changed_row(1, LSLACK, 5)}, "passive_slack_length_m"),
    ("origin at the insertion", {"m.csv": "ORIGIN_AT_INSERTION"}, "less than 1 mm apart"),
    ("missing column", {"m.csv": "name,group,side\nA,B,l\n"}, "missing column(s)"),
    ("unknown column", {"m.csv": "EXTRA_COLUMN"}, "unknown column(s) colour"),
    ("short row", {"m.csv": model_text() + "A,B,l,1,2\n"}, "expected 12 fields, got 5"),
    ("header only", {"m.csv": ",".join(MODEL_HEADER) + "\n"}, "no muscle rows"),
    ("empty file", {"m.csv": ""}, "missing column(s)"),
    ("a folder as the model file", {"m.csv/x": "inside"}, "is a folder, not a file"),
    ("no such model file", {}, "no such file"),
]


@pytest.mark.parametrize(
    ("label", "files", "fragment"), MODEL_CASES, ids=[c[0] for c in MODEL_CASES]
)
def test_bad_model_file(tmp_path, capsys, monkeypatch, label, files, fragment):
    if files.get("m.csv") == "ORIGIN_AT_INSERTION":
        rows = small_model_rows()
        rows[0][IX : IZ + 1] = rows[0][OX : OZ + 1]
        files = {"m.csv": model_text(rows)}
    elif files.get("m.csv") == "EXTRA_COLUMN":
        rows = [[*r, "blue"] for r in small_model_rows()]
        files = {"m.csv": model_text(rows, header=(*MODEL_HEADER, "colour"))}
    files = {**files, "s.toml": scenario_text().replace("model.csv", "m.csv")}
    for argv in (["check-model", "m.csv"], ["run", "s.toml", "--out", "o"]):
        expect_exit(tmp_path, capsys, monkeypatch, files, argv, 2, fragment)


def expect_exit(
    tmp_path: Path,
    capsys,
    monkeypatch,
    files: dict,
    argv,
    code: int,
    fragment: str | None,
    *,
    names_user_path: str | None = None,
) -> str:
    """Write ``files`` under tmp_path, run the CLI there, check the contract; returns stderr."""
    for rel, content in files.items():
        path = tmp_path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        (path.write_bytes if isinstance(content, bytes) else path.write_text)(content)
    monkeypatch.chdir(tmp_path)
    before = tree(tmp_path)
    got = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert got == code, (argv, out, err)
    assert "Traceback" not in err and "Traceback" not in out
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("spinestab: error: "), err
    if fragment is not None:
        assert fragment in lines[0], lines[0]
    if names_user_path is not None:
        assert names_user_path in lines[0] and ".spinestab-" not in lines[0], lines[0]
    assert tree(tmp_path) == before  # nothing written, nothing changed
    return lines[0]


def scenario_text(extra: str = "", motion: str = SMALL_MOTION) -> str:
    return 'name = "small"\n[model]\nfile = "model.csv"\n' + motion + extra


SCENARIO_CASES = [
    ("TOML syntax", "name = \n", "not valid TOML"),
    (
        "Bergmark q of 1e300",
        scenario_text('[stability]\nenabled = true\nstiffness = "bergmark"\nq = 1e300\n'),
        "stability.q = 1e+300 is outside the allowed range (0, 1000]",
    ),
    (
        "a motion of 1e308 seconds (frames beyond the float range)",
        scenario_text(motion=SMALL_MOTION.replace("duration_s = 1.0", "duration_s = 1e308")),
        "motion: inf frames exceed the limit of 200001",
    ),
    (
        "a motion of 1e300 seconds",
        scenario_text(motion=SMALL_MOTION.replace("duration_s = 1.0", "duration_s = 1e300")),
        "motion: 2e+301 frames exceed the limit of 200001",
    ),
    (
        "specific tension in Pa",
        scenario_text("[muscle]\nspecific_tension_MPa = 550000.0\n"),
        "specific_tension_MPa = 550000.0 MPa is outside the allowed range (0, 10]",
    ),
    (
        "substeps beyond memory",
        scenario_text("[simulation]\nsubsteps = 1000000000\n"),
        "simulation.substeps = 1000000000 is outside the allowed range [1, 1000]",
    ),
    (
        "a movement shorter than a sample",
        scenario_text().replace("duration_s = 1.0", "duration_s = 1e-300"),
        "is shorter than one sample interval",
    ),
    ("unknown key", scenario_text("colour = 1\n"), "unknown key(s) 'colour'"),
    (
        "wrong type",
        scenario_text().replace("duration_s = 1.0", 'duration_s = "long"'),
        "motion.duration_s",
    ),
    (
        "negative duration",
        scenario_text().replace("duration_s = 1.0", "duration_s = -1.0"),
        "motion.duration_s",
    ),
    ("zero rate", scenario_text().replace("rate_hz = 20.0", "rate_hz = 0.0"), "motion.rate_hz"),
    (
        "name '.'",
        scenario_text().replace('name = "small"', 'name = "."'),
        "at least one letter or digit",
    ),
    (
        "name '..'",
        scenario_text().replace('name = "small"', 'name = ".."'),
        "at least one letter or digit",
    ),
    (
        "name with a slash",
        scenario_text().replace('name = "small"', 'name = "a/b"'),
        "name = 'a/b'",
    ),
    (
        "posture out of range",
        scenario_text().replace("flexion = 20.0", "flexion = 95.0"),
        "motion.target_deg.flexion = 95.0 deg is outside",
    ),
    (
        "unknown criterion",
        scenario_text('[stability]\nenabled = true\ncriterion = "vibes"\n'),
        "stability.criterion",
    ),
    (
        "sweep too large",
        scenario_text("[sweep]\ngain = [" + ", ".join(str(g) for g in range(1001)) + "]\n"),
        "runs exceed the limit",
    ),
    (
        "missing model file",
        scenario_text().replace("model.csv", "nowhere.csv"),
        "nowhere.csv': no such file",
    ),
    (
        "latin-1 scenario",
        scenario_text('description = "caf\xe9"\n').encode("latin-1"),
        "is not UTF-8",
    ),
    (
        "reflex delay longer than the motion",
        scenario_text("[reflex]\nenabled = true\ndelay_ms = 5000.0\n"),
        "s.toml: reflex: a delay of 5000 ms is not shorter than the motion (1 s): the reflex "
        "would never act",
    ),
    (
        "pulse after the motion",
        scenario_text("[perturbation]\nenabled = true\nonset_s = 2.0\n"),
        "s.toml: perturbation: an onset of 2 s is outside the motion [0, 1) s: the pulse would "
        "never act",
    ),
    (
        "swept pulse after the motion",
        scenario_text(
            "[reflex]\ndelay_ms = 100.0\n[perturbation]\nenabled = true\n"
            "[sweep]\nperturbation_onset_s = [0.1, 1.5]\n"
        ),
        "s.toml: perturbation: an onset of 1.5 s is outside the motion",
    ),
]


@pytest.mark.parametrize(
    ("label", "text", "fragment"), SCENARIO_CASES, ids=[c[0] for c in SCENARIO_CASES]
)
def test_bad_scenario(tmp_path, capsys, monkeypatch, label, text, fragment):
    files = {"model.csv": model_text(), "s.toml": text}
    expect_exit(tmp_path, capsys, monkeypatch, files, ["run", "s.toml"], 2, fragment)


def samples_text(times=None, header="time_s,flexion_deg") -> str:
    times = list(times) if times is not None else [0.1 * k for k in range(11)]
    return header + "\n" + "".join(f"{t},{2.0 * k}\n" for k, t in enumerate(times))


SAMPLE_MOTION = '[motion]\ntype = "samples"\nfile = "angles.csv"\nrate_hz = 50.0\n'
SAMPLES_CASES = [
    (
        "time not increasing",
        samples_text([0, 0.1, 0.2, 0.2, 0.4, 0.5]),
        "angles.csv, line 5: time_s = 0.2 does not increase (previous 0.2)",
    ),
    ("unknown column", samples_text(header="time_s,flex_deg"), "header ['time_s', 'flex_deg']"),
    ("NaN sample", samples_text().replace("0.5,10.0", "0.5,nan"), "not finite"),
    ("latin-1 samples", (samples_text() + "# caf\xe9\n").encode("latin-1"), "is not UTF-8"),
    ("binary samples", b"time_s\0\x01\x02", "NUL byte"),
]


@pytest.mark.parametrize(
    ("label", "text", "fragment"), SAMPLES_CASES, ids=[c[0] for c in SAMPLES_CASES]
)
def test_bad_samples_file(tmp_path, capsys, monkeypatch, label, text, fragment):
    files = {
        "model.csv": model_text(),
        "angles.csv": text,
        "s.toml": scenario_text(motion=SAMPLE_MOTION),
    }
    expect_exit(tmp_path, capsys, monkeypatch, files, ["run", "s.toml"], 2, fragment)


def good(tmp_path: Path) -> dict:
    return {"model.csv": model_text(), "s.toml": scenario_text()}


CLI_CASES: list[tuple[str, Callable[[Path], dict], list, str]] = [
    ("unknown command", lambda p: {}, ["fly"], "invalid choice: 'fly'"),
    ("missing scenario", lambda p: {}, ["run", "nothing.toml"], "no scenario file 'nothing.toml'"),
    ("bundled name typo", lambda p: {}, ["run", "case9"], "bundled scenarios: "),
    (
        "a folder as the scenario",
        lambda p: {"sub/notes.txt": "x"},
        ["run", "sub"],
        "scenario 'sub' is a folder, not a scenario file (.toml)",
    ),
    (
        "negative rate for qstudy",
        lambda p: {},
        ["qstudy", "--out", "q", "--rate-hz", "-5"],
        "--rate-hz: expected a rate in (0, 100000] Hz, got -5.0",
    ),
    (
        "rate 0 for reproduce",
        lambda p: {},
        ["reproduce", "--out", "r", "--rate-hz", "0"],
        "--rate-hz: expected a rate in (0, 100000] Hz",
    ),
    (
        "rate nan for reproduce",
        lambda p: {},
        ["reproduce", "--out", "r", "--rate-hz", "nan"],
        "--rate-hz",
    ),
    (
        "negative q",
        good,
        ["qstudy", "s.toml", "--out", "q", "--q", "-1"],
        "--q: every Bergmark coefficient must be in (0, 1000]",
    ),
    (
        "q of 1e300",
        good,
        ["qstudy", "s.toml", "--out", "q", "--q", "4", "1e300"],
        "--q: every Bergmark coefficient must be in (0, 1000] (published values are 1-50), "
        "got [4.0, 1e+300]",
    ),
    (
        "--out names a file",
        lambda p: {**good(p), "o": "my file"},
        ["run", "s.toml", "--out", "o", "--overwrite"],
        "'o' exists and is not a folder",
    ),
    ("--out .", good, ["run", "s.toml", "--out", ".", "--overwrite"], "output folder '.'"),
    ("--out ..", good, ["run", "s.toml", "--out", "..", "--overwrite"], "output folder '..'"),
    (
        "--out the current folder",
        good,
        ["run", "s.toml", "--out", "CWD", "--overwrite"],
        "current folder or one of its parents",
    ),
    (
        "--out a user's folder",
        lambda p: {**good(p), "res/notes.txt": "mine", "res/thesis/chapter1.tex": "\\chapter{1}"},
        ["run", "s.toml", "--out", "res", "--overwrite"],
        "was not written by spinestab",
    ),
    (
        "--out an existing result without --overwrite",
        None,
        ["run", "s.toml", "--out", "res"],
        "already exists (use --overwrite",
    ),
    (
        "a user's file in a result folder",
        None,
        ["run", "s.toml", "--out", "res", "--overwrite"],
        "did not write (mine.txt)",
    ),
    (
        "reproduce into a user's folder",
        lambda p: {"rep/data.csv": "1,2"},
        ["reproduce", "--out", "rep", "--overwrite"],
        "was not written by spinestab",
    ),
    (
        "qstudy into a user's folder",
        lambda p: {**good(p), "q/keep": "x"},
        ["qstudy", "s.toml", "--out", "q", "--overwrite"],
        "was not written by spinestab",
    ),
]


@pytest.mark.parametrize(
    ("label", "files", "argv", "fragment"), CLI_CASES, ids=[c[0] for c in CLI_CASES]
)
def test_bad_command_line(tmp_path, capsys, monkeypatch, label, files, argv, fragment):
    if files is None:  # an existing spinestab result folder first
        for rel, text in good(tmp_path).items():
            (tmp_path / rel).write_text(text)
        monkeypatch.chdir(tmp_path)
        assert cli.main(["run", "s.toml", "--out", "res", "--no-figures"]) == 0
        capsys.readouterr()
        files = {"res/mine.txt": "notes"} if "user's file" in label else {}
    else:
        files = files(tmp_path)
    argv = [str(tmp_path) if a == "CWD" else a for a in argv]
    expect_exit(tmp_path, capsys, monkeypatch, files, argv, 2, fragment)


def test_a_users_backup_name_next_to_the_output_survives(tmp_path, capsys, monkeypatch):
    for rel, text in good(tmp_path).items():
        (tmp_path / rel).write_text(text)
    (tmp_path / ".res.old").mkdir()
    (tmp_path / ".res.old" / "precious.txt").write_text("keep me")
    monkeypatch.chdir(tmp_path)
    for _ in range(2):
        assert cli.main(["run", "s.toml", "--out", "res", "--no-figures", "--overwrite"]) == 0
    assert (tmp_path / ".res.old" / "precious.txt").read_text() == "keep me"
    names = sorted(p.name for p in tmp_path.iterdir())
    assert names == [".res.old", "model.csv", "res", "s.toml"]
    assert (tmp_path / "res" / MARKER).is_file()


# ------------------------------------------------------------------ signals, real processes


def messages(stderr: str) -> list[str]:
    """The error and warning lines of stderr, without the progress lines ("  <phase> ...")."""
    return [line for line in stderr.splitlines() if line.strip() and not line.startswith("  ")]


def spinestab_command() -> list[str]:
    exe = Path(sys.executable).with_name("spinestab")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "spinestab"]


def start_reproduce(folder: Path) -> subprocess.Popen:
    (folder / "notes.txt").write_text("the user's own file")
    return subprocess.Popen(
        [*spinestab_command(), "reproduce", "--out", "rep", "--rate-hz", "100", "--no-figures"],
        cwd=folder,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def wait_for_temporary(folder: Path, proc: subprocess.Popen, timeout: float = 120.0) -> Path:
    """The run's temporary folder, once it holds a finished stage (work under way)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        assert proc.poll() is None, proc.communicate()
        for entry in folder.glob(".rep.spinestab-*.tmp"):
            if (entry / "case1" / MARKER).is_file():
                return entry
        time.sleep(0.05)
    proc.kill()
    pytest.fail("the run never started writing")


@pytest.mark.slow
@pytest.mark.parametrize(
    ("sig", "code", "word"),
    [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")],
)
def test_interrupting_a_run_removes_its_temporary_folder(tmp_path, sig, code, word):
    proc = start_reproduce(tmp_path)
    wait_for_temporary(tmp_path, proc)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == code, err
    lines = err.strip().splitlines()
    assert lines == [f"spinestab: error: {word} ({sig.name}); no results were published"]
    assert "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]
    assert (tmp_path / "notes.txt").read_text() == "the user's own file"


#: A real ``spinestab check-model`` process that sends itself ``SIG`` when it first imports
#: ``TRIGGER`` (the command-line module's numpy: before the command's own handling) or when
#: it parses its arguments (``parse_args``).
SIGNAL_WHILE_STARTING = """
import argparse, builtins, os, signal, sys
sig, trigger = signal.{sig}, {trigger!r}
real_import, real_parse = builtins.__import__, argparse.ArgumentParser.parse_args
def hooked_import(name, *args, **kwargs):
    if name == trigger:
        builtins.__import__ = real_import
        os.kill(os.getpid(), sig)
    return real_import(name, *args, **kwargs)
def hooked_parse(self, *args, **kwargs):
    if trigger == "parse_args":
        os.kill(os.getpid(), sig)
    return real_parse(self, *args, **kwargs)
builtins.__import__ = hooked_import
argparse.ArgumentParser.parse_args = hooked_parse
sys.argv = ["spinestab", "check-model"]
from spinestab.__main__ import main
sys.exit(main())
"""


@pytest.mark.parametrize("trigger", ["numpy", "parse_args"])
@pytest.mark.parametrize(
    ("sig", "code", "word"),
    [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")],
)
def test_a_signal_while_the_command_starts_is_one_line(tmp_path, trigger, sig, code, word):
    probe = SIGNAL_WHILE_STARTING.format(sig=sig.name, trigger=trigger)
    proc = subprocess.run(
        [sys.executable, "-c", probe], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == code, proc.stderr
    what = "nothing was written" if trigger == "numpy" else "no results were published"
    assert proc.stderr.splitlines() == [f"spinestab: error: {word} ({sig.name}); {what}"]
    assert proc.stdout == "" and list(tmp_path.iterdir()) == []


#: A real ``spinestab run`` process that sends itself ``SIG`` as the command hands its
#: signal handlers back at its end, just ``WHEN`` the first is put back ("before": the
#: command's own handler still set; "after": the entry point's).
SIGNAL_WHILE_HANDING_BACK = """
import os, signal, sys
import spinestab.__main__ as entry
sig, when, real = signal.{sig}, {when!r}, signal.signal
def hooked(signum, handler):
    # The entry point sets its handler for SIGINT and SIGTERM; the third setting is the
    # command's hand-back.
    if handler is entry._on_signal:
        hooked.count += 1
    if handler is entry._on_signal and hooked.count == 3:
        if when == "before":
            os.kill(os.getpid(), sig)
        previous = real(signum, handler)
        if when == "after":
            os.kill(os.getpid(), sig)
        return previous
    return real(signum, handler)
hooked.count = 0
signal.signal = hooked
sys.argv = ["spinestab", "run", "s.toml", "--out", "res", "--no-figures"]
sys.exit(entry.main())
"""


@pytest.mark.parametrize("when", ["before", "after"])
@pytest.mark.parametrize(
    ("sig", "code", "word"),
    [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")],
)
def test_a_signal_as_the_command_ends_is_one_line_naming_its_results(
    tmp_path, when, sig, code, word
):
    """After 'wrote res': no traceback (SIGTERM exited 1 with one), the results named."""
    for rel, text in good(tmp_path).items():
        (tmp_path / rel).write_text(text)
    probe = SIGNAL_WHILE_HANDING_BACK.format(sig=sig.name, when=when)
    proc = subprocess.run(
        [sys.executable, "-c", probe], cwd=tmp_path, capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == code, proc.stderr
    assert proc.stdout.startswith("wrote res")
    assert proc.stderr.splitlines()[-1] == (
        f"spinestab: error: {word} ({sig.name}); res had been written (complete) before it"
    )
    assert "Traceback" not in proc.stderr and (tmp_path / "res" / MARKER).is_file()


@pytest.mark.parametrize("argv", [["scenarios"], ["run", "s.toml", "--out", "res", "--no-figures"]])
def test_a_reader_that_left_the_pipe_ends_the_command_as_sigpipe_would(tmp_path, argv):
    """Standard output into a pipe whose reader has gone (``| head``): no error message
    (it said 'Broken pipe', exit 2), the exit status of a SIGPIPE, a result that was
    published kept."""
    for rel, text in good(tmp_path).items():
        (tmp_path / rel).write_text(text)
    read, write = os.pipe()
    os.close(read)  # the reader is gone before the command writes
    try:
        proc = subprocess.run(
            [*spinestab_command(), *argv],
            cwd=tmp_path,
            stdout=write,
            stderr=subprocess.PIPE,
            text=True,
            timeout=300,
        )
    finally:
        os.close(write)
    assert proc.returncode == 128 + signal.SIGPIPE, proc.stderr
    assert "Broken pipe" not in proc.stderr and "Traceback" not in proc.stderr
    assert "Exception ignored" not in proc.stderr
    if argv[0] == "run":
        assert (tmp_path / "res" / MARKER).is_file()


@pytest.mark.slow
def test_a_killed_runs_leftovers_are_removed_by_the_next_run(tmp_path, capsys, monkeypatch):
    proc = start_reproduce(tmp_path)
    left = wait_for_temporary(tmp_path, proc)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert left.is_dir() and not (tmp_path / "rep").exists()
    for rel, text in good(tmp_path).items():
        (tmp_path / rel).write_text(text)
    monkeypatch.chdir(tmp_path)
    assert cli.main(["run", "s.toml", "--out", "next", "--no-figures"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "model.csv",
        "next",
        "notes.txt",
        "s.toml",
    ]


# ------------------------------------------------------------------ file systems


@contextlib.contextmanager
def mounted(point: Path, options: str):
    """A tmpfs mounted at ``point`` (root only; skipped where the machine does not allow)."""
    point.mkdir()
    if os.geteuid() != 0:
        pytest.skip("mounting a small file system needs root")
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(point)], capture_output=True, text=True
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield point
    finally:
        subprocess.run(["umount", "-l", str(point)], check=False)


def test_a_read_only_output_location_fails_before_computing(tmp_path, capsys, monkeypatch):
    with mounted(tmp_path / "ro", "ro,size=64k"):
        line = expect_exit(
            tmp_path,
            capsys,
            monkeypatch,
            good(tmp_path),
            ["run", "s.toml", "--out", "ro/res"],
            2,
            "read-only file system",
            names_user_path="'ro/res'",
        )
        assert "cannot write the output folder" in line


def test_a_full_output_location_fails_before_computing(tmp_path, capsys, monkeypatch):
    with mounted(tmp_path / "small", "size=32k"):
        line = expect_exit(
            tmp_path,
            capsys,
            monkeypatch,
            good(tmp_path),
            ["run", "s.toml", "--out", "small/res"],
            2,
            "not enough free space",
            names_user_path="'small/res'",
        )
        assert "MB needed" in line


def test_a_disk_that_fills_while_writing_leaves_nothing(tmp_path):
    from spinestab.errors import OutputError
    from spinestab.io.folders import atomic_directory

    with mounted(tmp_path / "small", "size=64k") as point:
        (point / "mine.txt").write_text("the user's own file")
        with (
            pytest.raises(OutputError, match="No space left on device; nothing was written") as err,
            atomic_directory(point / "res") as tmp,
        ):
            (tmp / "big.bin").write_bytes(b"\0" * 200_000)
        assert str(point / "res") in str(err.value) and ".spinestab-" not in str(err.value)
        assert sorted(p.name for p in point.iterdir()) == ["mine.txt"]


def test_a_location_made_read_only_while_writing_names_the_temporary_left(tmp_path):
    """Remounted read-only mid-write: the output error says the temporary folder could not
    be removed (it said 'nothing was written' only); a run after this process (its owner)
    has gone removes it (test_a_killed_runs_leftovers_are_removed_by_the_next_run)."""
    from spinestab.errors import OutputError
    from spinestab.io.folders import atomic_directory

    with mounted(tmp_path / "ro", "size=1m") as point:
        with pytest.raises(OutputError, match="could not be removed there") as err:
            with atomic_directory(point / "res") as tmp:
                (tmp / "a.csv").write_text("first")
                subprocess.run(["mount", "-o", "remount,ro", str(point)], check=True)
                (tmp / "b.csv").write_text("second")
        assert "Read-only file system; nothing was written" in str(err.value)
        left = [p.name for p in point.iterdir()]
        assert len(left) == 1 and left[0].startswith(".res.spinestab-")
        assert str(point / left[0]) in str(err.value)
        subprocess.run(["mount", "-o", "remount,rw", str(point)], check=True)


def test_a_disk_that_fills_while_figures_are_drawn_is_an_output_error(tmp_path, monkeypatch):
    """Room for the tables but not for every figure (a file system out of inodes, the
    figures drawn side by side in forked children): exit 2, the output error of a full
    disk, nothing left; it was an internal error (exit 1)."""
    for rel, text in good(tmp_path).items():
        (tmp_path / rel).write_text(text)
    monkeypatch.chdir(tmp_path)
    assert cli.main(["run", "s.toml", "--out", "tables", "--no-figures"]) == 0
    entries = sum(1 for _ in (tmp_path / "tables").rglob("*"))
    # The mount's root, the temporary folder, its tables and figures/, and one figure.
    with mounted(tmp_path / "small", f"size=10m,nr_inodes={entries + 4}") as point:
        (point / "mine.txt").write_text("the user's own file")
        before = tree(point)
        proc = subprocess.run(
            [*spinestab_command(), "run", "s.toml", "--out", str(point / "res")],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.splitlines()
        assert lines[-1] == (
            f"spinestab: error: writing the output folder {str(point / 'res')!r} failed: "
            "No space left on device; nothing was written"
        )
        # Before it only the phases that ran longer than a second (a loaded machine).
        assert all(line.startswith("  ") and "Traceback" not in line for line in lines[:-1])
        assert tree(point) == before


# ------------------------------------------------------------------ two runs at once


@pytest.mark.slow
def test_of_two_concurrent_runs_into_one_folder_exactly_one_wins(tmp_path):
    for rel, text in good(tmp_path).items():
        (tmp_path / rel).write_text(text)
    cmd = [*spinestab_command(), "run", "s.toml", "--out", "res"]  # figures: a second or two
    procs = [
        subprocess.Popen(
            cmd, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for _ in range(2)
    ]
    results = [(p.wait(timeout=300), *p.communicate()) for p in procs]
    codes = sorted(code for code, _, _ in results)
    assert codes == [0, 2], results
    loser = next(err for code, _, err in results if code == 2)
    lines = messages(loser)
    assert len(lines) == 1 and ("another run" in lines[0] or "already exists" in lines[0])
    winner = next(out for code, out, _ in results if code == 0)
    assert winner.startswith("wrote res")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.csv", "res", "s.toml"]


def test_a_pulse_cut_by_the_end_of_the_motion_is_a_one_line_warning(tmp_path):
    for rel, text in good(tmp_path).items():
        (tmp_path / rel).write_text(text)
    scenario = tmp_path / "s.toml"
    scenario.write_text(
        scenario.read_text() + "[perturbation]\nenabled = true\nonset_s = 0.95\nduration_s = 0.2\n"
    )
    done = subprocess.run(
        [*spinestab_command(), "run", "s.toml", "--out", "res", "--no-figures"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    assert messages(done.stderr) == [
        "spinestab: warning: perturbation: the pulse from 0.95 s for 0.2 s ends after the "
        "motion (1 s); only its first 0.05 s act"
    ]


@pytest.mark.slow
def test_a_read_only_install_without_a_cache_folder_compiles_uncached(tmp_path):
    import shutil

    import spinestab

    package = Path(spinestab.__file__).parent
    with mounted(tmp_path / "install", "size=64m") as root:
        shutil.copytree(package, root / "spinestab", ignore=shutil.ignore_patterns("__pycache__"))
        for rel, text in good(tmp_path).items():
            (tmp_path / rel).write_text(text)
        scenario = tmp_path / "s.toml"
        scenario.write_text(scenario.read_text() + "[reflex]\nenabled = true\ndelay_ms = 50.0\n")
        (root / "home").mkdir()
        remount = subprocess.run(["mount", "-o", "remount,ro", str(root)], capture_output=True)
        if remount.returncode != 0:
            pytest.skip("cannot remount read-only here")
        env = {
            k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME")
        }
        env.update(HOME=str(root / "home"), PYTHONPATH=str(root), PYTHONDONTWRITEBYTECODE="1")
        command = [sys.executable, "-m", "spinestab"]
        version = subprocess.run(
            [*command, "--version"], env=env, capture_output=True, text=True, timeout=120
        )
        assert version.returncode == 0 and version.stdout.startswith("spinestab "), version
        run = subprocess.run(
            [*command, "run", "s.toml", "--out", "res", "--no-figures"],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert run.returncode == 0, run.stderr
        # Compiling uncached takes seconds: the phase is announced while it runs.
        assert "  compiling the forward kernels (once after installation) ..." in run.stderr
        assert messages(run.stderr) == [
            "spinestab: warning: no writable cache folder for the compiled kernels: they are "
            "compiled in every process (about 10 s); set NUMBA_CACHE_DIR to a writable folder "
            "to keep them"
        ]
        assert (tmp_path / "res" / "forward").is_dir()


@pytest.mark.parametrize(
    "callback",
    [lambda ref: cli._on_signal(signal.SIGINT, None), raise_interrupt],
    ids=["the handler's", "any"],
)
def test_a_signal_whose_exception_python_dropped_publishes_nothing(
    tmp_path, capsys, monkeypatch, callback
):
    # Python runs a signal's handler in whatever the main thread executes; in a weakref
    # callback (a WeakSet's, in the run where this was seen) its KeyboardInterrupt is
    # dropped and the run goes on. The command still exits 130 with its one line, no
    # traceback, and writes nothing (a KeyboardInterrupt from anywhere else as well).
    from spinestab.io import osim

    real = osim.write_file_atomically

    def interrupted_on_the_way(*args, **kwargs):
        drop_in_weakref_callback(callback)  # the SIGINT's exception: dropped by Python
        return real(*args, **kwargs)

    monkeypatch.setattr(osim, "write_file_atomically", interrupted_on_the_way)
    out = tmp_path / "model.osim"
    assert cli.main(["export-osim", "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [
        "spinestab: error: interrupted (SIGINT); no results were published"
    ]
    assert "Traceback" not in err and "Exception ignored" not in err
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setattr(osim, "write_file_atomically", real)
    assert cli.main(["export-osim", "--out", str(out)]) == 0  # nothing left pending


def test_an_interrupt_while_the_replaced_folder_is_removed_says_the_result_is_written(
    tmp_path, monkeypatch, capsys
):
    """--overwrite publishes the new folder by two renames, then removes the old one: a
    Ctrl-C (a real SIGINT) during that removal said "no results were published" over a
    complete new result. It now says the result was written; the new folder is whole."""
    from spinestab import cli
    from spinestab.io import folders

    for name, text in good(tmp_path).items():
        (tmp_path / name).write_text(text, encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    argv = ["run", "s.toml", "--out", "res", "--no-figures"]
    assert cli.main(argv) == 0
    first = json.loads((tmp_path / "res" / folders.MARKER).read_text())["run_id"]
    real = folders.shutil.rmtree

    def interrupted(path, *args, **kwargs):
        if str(path).endswith(".old"):
            os.kill(os.getpid(), signal.SIGINT)
        return real(path, *args, **kwargs)

    monkeypatch.setattr(folders.shutil, "rmtree", interrupted)
    assert cli.main([*argv, "--overwrite"]) == 130
    err = capsys.readouterr().err
    assert "res had been written (complete) before it" in err and "no results" not in err
    marker = json.loads((tmp_path / "res" / folders.MARKER).read_text())
    assert marker["run_id"] != first and marker["state"] == "complete"
    # The old folder renamed aside was left by the interrupt; the next run into this
    # parent removes it (under the parent's lock: no publication can be under way).
    left = [p for p in tmp_path.iterdir() if p.name.endswith(".old")]
    assert len(left) == 1 and first in left[0].name
    monkeypatch.setattr(folders.shutil, "rmtree", real)
    assert cli.main(["run", "s.toml", "--out", "other", "--no-figures"]) == 0
    assert not left[0].exists() and (tmp_path / "res" / "status.csv").is_file()


def test_qstudy_reports_the_frames_that_did_not_solve(tmp_path, capsys):
    """A q study whose frames cannot be held (a 5000 N·m flexion moment on the small
    model) printed its sign patterns and exited 0, its failures only counted per q in
    status.csv. Now, as run does, it names the frames on stderr and exits 1."""
    from spinestab import cli

    files = good(tmp_path)
    files["s.toml"] = scenario_text("[external]\nmoment_Nm = { flexion = 5000.0 }\n")
    for name, text in files.items():
        (tmp_path / name).write_text(text, encoding="utf-8")
    out = tmp_path / "q"
    argv = ["qstudy", str(tmp_path / "s.toml"), "--out", str(out), "--no-figures", "--q", "10"]
    assert cli.main(argv) == 1
    captured = capsys.readouterr()
    assert "frames not solved to optimality" in captured.err and "frame 0 " in captured.err
    assert "frame solutions not optimal or not stabilised" in captured.out
    assert (out / "status.csv").is_file()


def test_overwrite_refuses_a_result_whose_file_the_user_edited(tmp_path, monkeypatch, capsys):
    """A result file edited in place (notes added to a table) was replaced unseen by
    --overwrite: the marker listed names only. It now keeps each file's size and
    modification time, and a changed file stops the overwrite, named, with nothing
    touched."""
    from spinestab import cli

    for name, text in good(tmp_path).items():
        (tmp_path / name).write_text(text, encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    argv = ["run", "s.toml", "--out", "res", "--no-figures"]
    assert cli.main(argv) == 0
    edited = tmp_path / "res" / "status.csv"
    edited.write_text(edited.read_text(encoding="utf-8") + "my note\n", encoding="utf-8")
    capsys.readouterr()
    assert cli.main([*argv, "--overwrite"]) == 2
    assert "changed since spinestab wrote them (status.csv)" in capsys.readouterr().err
    assert edited.read_text(encoding="utf-8").endswith("my note\n")


def test_an_empty_folder_made_for_the_results_keeps_its_permissions(tmp_path, monkeypatch):
    """--out an empty folder the user made private (mode 700): it was replaced by a new
    folder with the umask's permissions, the results world-readable."""
    from spinestab import cli

    for name, text in good(tmp_path).items():
        (tmp_path / name).write_text(text, encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "private").mkdir(mode=0o700)
    os.chmod(tmp_path / "private", 0o700)
    assert cli.main(["run", "s.toml", "--out", "private", "--no-figures"]) == 0
    assert (tmp_path / "private").stat().st_mode & 0o777 == 0o700
    assert (tmp_path / "private" / "status.csv").is_file()
