"""The result store of a parameter study: one xarray Dataset in ``DIR/study.zarr``.

Dimension ``run`` (one entry per run of the design, in design order), ``group`` (muscle
groups) and ``batch``. Variables: the sampled parameters (file units, their names), the
per-run measures (:data:`spinestab.study.batches.MEASURES`: errors in degrees, peak L5-S1
compression and shear in newtons), ``peak_feedback``
(run, group), ``finite`` (run), optionally ``position_error`` (run, sample) with its
``sample_time_s``, and ``batch_done`` (batch). Attributes: the resolved scenario, the
design, seed, versions and timings. It opens with ``xarray.open_zarr(DIR / "study.zarr")``.

The store is created whole before the first run (parameters written, measures NaN) and
filled region by region, one batch (one zarr chunk along ``run``) at a time, as batches
finish; ``batch_done[b]`` is set only after the region of batch ``b`` is written, so a
study interrupted at any point continues from the batches marked done, and rewriting a
batch writes the same chunk with the same numbers (nothing duplicated).

A study folder, unlike the atomic result folders of :mod:`spinestab.io.folders`, is
written in place, so that it can be continued: this is the one exception to atomic
publication. It is claimed by its marker :data:`MARKER` (``status`` ``"in_progress"`` or
``"complete"``); spinestab continues (``resume``) or replaces (``overwrite``) only a folder
that carries its marker and holds nothing but what a study writes; any other folder is
never touched. A lock on the folder keeps two processes from writing one study.

A complete study that ``overwrite`` replaces is not deleted when the new study starts: its
entries move into :data:`REPLACED` inside the folder (renames, nothing copied), which the
new study removes once it is complete and puts back if it ends before its first batch. An
interruption part-way through either move (only SIGKILL or a power cut can: signals wait)
leaves the kept folder without its marker, which means that its entries belong to the
study whose marker is at the top; the next claim moves them back.
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import json
import os
import re
import shutil
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spinestab.errors import InputError, OutputError, SpinestabWarning, os_error_text
from spinestab.io.folders import STUDY_MARKER, check_output_name, signals_deferred

__all__ = ["MARKER", "REPLACED", "STORE", "StudyFolder", "claim_folder", "folder_status"]

#: Marker of a study folder spinestab created.
MARKER = STUDY_MARKER
#: The zarr store inside a study folder.
STORE = "study.zarr"
#: Inside a study folder: the complete study that ``overwrite`` replaced, kept until the
#: new one is complete.
REPLACED = ".spinestab-replaced"
#: Entries a study writes at the top of its folder (figures/ and the summaries).
_OWN = (
    MARKER,
    STORE,
    "summary.md",
    "summary.csv",
    "sensitivity.csv",
    "sobol.csv",
    "figures",
    "scenario.toml",
)
#: The figures a study draws (:func:`spinestab.plot.save_study_figures`).
_FIGURES = frozenset(
    {"ecdf.png", "histograms.png", "end_error_maps.png", "sensitivity.png", "sobol.png", "grid.png"}
)
#: The temporary a marker is written to before it is renamed into place.
_MARKER_TMP = f".{MARKER}.tmp"
#: Entries being removed: renamed to this (with the process id) first, so that a removal
#: cut part-way leaves one name that is the study's own leftover, never a half-removed
#: store whose remains would look like a user's files.
_REMOVING = ".spinestab-removing"
#: Top-level temporaries a study writes: its marker's, its store's while created, and
#: entries being removed.
_OWN_TEMPORARY = re.compile(
    rf"^({re.escape(_MARKER_TMP)}|\.study\.zarr\.\d+\.tmp|{re.escape(_REMOVING)}\.\d+\.\d+)$"
)
#: What zarr v2 writes in an array's folder: its metadata and chunk keys ("." between the
#: dimensions' indices), each also as the ``<key>.<uuid hex>.partial`` a write interrupted
#: by SIGKILL leaves (zarr writes a file aside and renames it).
_ARRAY_ENTRY = re.compile(r"^(\.zarray|\.zattrs|\d+(\.\d+)*)(\.[0-9a-f]{32}\.partial)?$")
#: What it writes at the top of the store.
_STORE_ENTRY = re.compile(r"^(\.zgroup|\.zattrs|\.zmetadata)(\.[0-9a-f]{32}\.partial)?$")


#: Of :data:`_OWN`, the folders (the others are files).
_OWN_FOLDERS = frozenset({STORE, "figures"})


def _own(name: str) -> bool:
    """Whether a top-level name is one a study writes (its kept :data:`REPLACED` aside)."""
    return name in _OWN or bool(_OWN_TEMPORARY.match(name))


def _own_entry(p: Path) -> bool:
    """Whether ``p`` is a study's own top-level entry: its name, and its kind (a folder
    named like a summary file is the user's; links are never a study's)."""
    if not _own(p.name) or p.is_symlink():
        return False
    if p.name in _OWN:
        return p.is_dir() if p.name in _OWN_FOLDERS else p.is_file()
    return p.is_file() if p.name == _MARKER_TMP else p.is_dir()


def _foreign(out: Path, *, kept: bool = True) -> list[str]:
    """Entries of a study folder that a study does not write, as paths relative to it: at
    the top, in ``figures/``, in the store (a consolidated zarr v2 group of arrays) and, with
    ``kept``, in the replaced study kept in :data:`REPLACED` (a study folder itself)."""
    bad = [
        p.name
        for p in sorted(out.iterdir())
        if not _own_entry(p) and not (kept and p.name == REPLACED)
    ]
    replaced = out / REPLACED
    if kept and replaced.is_dir() and not replaced.is_symlink():
        bad += [f"{REPLACED}/{name}" for name in _foreign(replaced, kept=False)]
    elif kept and (replaced.is_symlink() or replaced.exists()):  # a file, a link: not ours
        bad.append(REPLACED)
    figures = out / "figures"
    if figures.is_dir():
        bad += [
            f"figures/{p.name}"
            for p in sorted(figures.iterdir())
            if p.name not in _FIGURES or not p.is_file()
        ]
    elif figures.exists():
        bad.append("figures")
    store = out / STORE
    if store.is_dir():
        for p in sorted(store.iterdir()):
            if p.is_file() and _STORE_ENTRY.match(p.name):
                continue
            if p.is_dir() and (p / ".zarray").is_file():
                bad += [
                    f"{STORE}/{p.name}/{c.name}"
                    for c in sorted(p.iterdir())
                    if not (c.is_file() and _ARRAY_ENTRY.match(c.name))
                ]
                continue
            bad.append(f"{STORE}/{p.name}")
    elif store.exists():
        bad.append(STORE)
    return bad


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def _read(folder: Path) -> dict | None:
    try:
        data = json.loads((folder / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("tool") != "spinestab" or data.get("kind") != "study":
        return None
    return data


def folder_status(folder: Path) -> str | None:
    """The status of the study in ``folder`` (``"in_progress"`` or ``"complete"``), None
    when it holds none."""
    marker = _read(Path(folder))
    return None if marker is None else marker.get("status")


def _remove(entry: Path, room: Path) -> None:
    """Remove a file, or a folder by renaming it into ``room`` as a :data:`_REMOVING` name
    first (one rename: a removal cut part-way leaves only that leftover, which
    :func:`_clear_leftovers` removes at the next claim)."""
    if entry.is_dir() and not entry.is_symlink():
        aside = room / f"{_REMOVING}.{os.getpid()}.{time.monotonic_ns()}"
        os.rename(entry, aside)
        shutil.rmtree(aside)
    else:
        entry.unlink()


def _clear_leftovers(out: Path) -> None:
    """Remove what removals cut part-way left (:data:`_REMOVING` names) in ``out``."""
    for p in out.glob(f"{_REMOVING}.*"):
        if _OWN_TEMPORARY.match(p.name) and p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)


def _remove_own(folder: Path, *, keep: tuple[str, ...] = ()) -> None:
    """Remove the entries a study writes at the top of ``folder`` (but ``keep``), the marker
    last: a removal cut part-way leaves a marked study folder, which the next claim may
    replace (never a kept study's entries that would seem to belong to the study at the
    top)."""
    for p in sorted(folder.iterdir(), key=lambda p: p.name == MARKER):
        if _own_entry(p) and p.name not in keep:
            _remove(p, folder)


def _move_study(src: Path, dst: Path, *, marker_last: bool) -> None:
    """Move a study's top-level entries from ``src`` into ``dst`` by renaming them (one file
    system: nothing is copied). The marker moves last when the entries leave the folder
    its marker names, first when they come back, so that a folder cut part-way is always
    the kept folder without a marker (:func:`_recover` finishes it)."""
    names = sorted(
        p.name
        for p in src.iterdir()
        if _own_entry(p) and p.name != MARKER and not p.name.startswith(_REMOVING)
    )
    marker = [MARKER] if (src / MARKER).exists() else []
    order = [*names, *marker] if marker_last else [*marker, *names]
    clash = [name for name in order if (dst / name).exists() or (dst / name).is_symlink()]
    if clash:  # checked before anything moves: never half a study on each side
        raise OutputError(f"{', '.join(repr(str(dst / c)) for c in clash)} in the way")
    for name in order:
        os.rename(src / name, dst / name)


def _recover(out: Path) -> None:
    """Finish a move between ``out`` and its kept :data:`REPLACED` that was cut part-way
    (a kept folder without its marker), or put back a kept study whose replacement never
    wrote its own marker: in both the entries belong at the top."""
    replaced = out / REPLACED
    if not replaced.is_dir() or replaced.is_symlink():
        return
    if (replaced / MARKER).exists() and (out / MARKER).exists():
        return  # a kept study beside the study that replaces it: as it should be
    if _foreign(replaced, kept=False):
        return  # not only a study's entries: left for the checks to name
    try:
        _move_study(replaced, out, marker_last=False)
    except OutputError as exc:
        raise OutputError(
            f"--out {str(out)!r}: the study kept in {str(replaced)!r} belongs at the top but "
            f"cannot go back there: {exc}; spinestab left both as they are: move that away "
            "and run the command again"
        ) from exc
    replaced.rmdir()


@dataclass
class StudyFolder:
    """A claimed study folder (held locked until :meth:`release`)."""

    path: Path
    fingerprint: str
    resumed: bool
    _lock: int
    #: The folders the claim made (the study's and missing parents, innermost first):
    #: :meth:`abandon` removes them too when nothing else is in them.
    created: tuple[Path, ...] = ()
    #: Whether the claim moved the study it replaces into :data:`REPLACED` (False when a
    #: study kept there was replaced by an earlier claim).
    kept_here: bool = False
    #: Set once :meth:`complete` has marked the study complete.
    completed: bool = False

    @property
    def store(self) -> Path:
        return self.path / STORE

    @property
    def replaced(self) -> Path | None:
        """The folder holding the complete study this one replaces, while it is kept."""
        kept = self.path / REPLACED
        return kept if (kept / MARKER).exists() else None

    def _write_marker(self, status: str, **extra) -> None:
        data = _read(self.path) or {}
        data.update(
            tool="spinestab",
            kind="study",
            status=status,
            fingerprint=self.fingerprint,
            updated_utc=_now(),
            **extra,
        )
        data.setdefault("created_utc", data["updated_utc"])
        tmp = self.path / _MARKER_TMP
        tmp.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
        os.replace(tmp, self.path / MARKER)

    def complete(self) -> None:
        """Mark the study complete, then remove the study it replaced (if one was kept and
        holds nothing but a study's entries; otherwise it stays, for the user to see)."""
        # One step for signals: a signal meanwhile comes once the study is complete and the
        # study it replaced is gone (or, holding a user's file, said to stay).
        with signals_deferred():
            self._write_marker("complete")
            self.completed = True
            kept = self.replaced
            foreign = [] if kept is None else _foreign(kept, kept=False)
            if kept is not None and not foreign:
                _remove(kept, self.path)
        if foreign:
            warnings.warn(
                f"the study this one replaced stays in {kept}: it holds files a study did "
                f"not write ({', '.join(foreign[:5])}); remove it when it is no longer needed",
                SpinestabWarning,
                stacklevel=2,
            )

    def abandon(self) -> None:
        """Remove what this study wrote (its marker, store, scenario, temporaries), put back
        the study it replaced, if one was kept, and remove the folders the claim made once
        empty: a study that ran no batch leaves the folder as it found it. Anything else in
        the folder (a file the user put there meanwhile) stays, with the folder. Call while
        the folder is held, before :meth:`release`; only for a folder that was not resumed
        (a resumed one holds batches of an earlier run)."""
        if self.resumed:
            raise RuntimeError("a resumed study folder holds earlier batches: not abandoned")
        foreign = _foreign(self.path, kept=False)
        _remove_own(
            self.path,
            keep=tuple(
                p.name
                for p in self.path.iterdir()
                if any(f == p.name or f.startswith(f"{p.name}/") for f in foreign)
            ),
        )
        kept = self.replaced
        if kept is not None:
            _move_study(kept, self.path, marker_last=False)
            if not any(kept.iterdir()):  # a user's file put there stays, with the folder
                kept.rmdir()
        for folder in self.created:
            try:
                folder.rmdir()  # only when empty
            except OSError:
                break

    def release(self) -> None:
        os.close(self._lock)


def claim_folder(
    out: Path, fingerprint: str, *, resume: bool = False, overwrite: bool = False
) -> StudyFolder:
    """Claim ``out`` for a study with design ``fingerprint``.

    * absent or empty: created and marked in progress;
    * a study folder in progress: continued with ``resume`` (same design only), replaced
      with ``overwrite``, refused otherwise;
    * a complete study folder: replaced with ``overwrite`` (kept in :data:`REPLACED` until
      the new study is complete); with ``resume`` of the same design it is returned as is
      (nothing left to run);
    * anything else (a file, a folder spinestab did not create or holding other files, the
      current folder or one of its parents): refused, never touched.

    Raises
    ------
    InputError
        The folder cannot be used as asked (the message says why and what to pass).
    OutputError
        The folder cannot be created, or another process holds it.
    """
    out = Path(out)
    check_output_name(out)
    if out.is_symlink() and not out.exists():
        raise InputError(
            f"--out {str(out)!r} is a symbolic link to {os.path.realpath(out)!r}, which does "
            "not exist: make that folder, or choose another --out"
        )
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {str(out)!r} is a file, not a folder")
    created = [q for q in (out, *out.parents) if not q.exists() and not q.is_symlink()]
    try:
        out.mkdir(parents=True, exist_ok=True)
        lock = os.open(out, os.O_RDONLY)
    except OSError as exc:
        raise OutputError(f"cannot create the study folder {str(out)!r}: {exc}") from exc
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        os.close(lock)
        raise OutputError(
            f"another spinestab process is writing the study in {str(out)!r}"
        ) from exc
    # Checked while held, so that no other spinestab process changes the folder meanwhile;
    # a refusal happens only for a folder that existed (nothing was created). Signals wait
    # until the folder is claimed whole; one that came meanwhile puts it back as it was.
    folder = None
    try:
        with signals_deferred():
            if _read(out) is not None or _read(out / REPLACED) is not None:
                _clear_leftovers(out)  # a study folder's own leftovers, never another's
            _recover(out)
            marker = _check_claim(out, fingerprint, resume=resume, overwrite=overwrite)
            resumed = bool(marker) and resume and not overwrite
            complete = marker is not None and marker.get("status") == "complete"
            if marker is not None and not resumed:
                _replace(out, complete=complete)
            folder = StudyFolder(
                out,
                fingerprint,
                resumed,
                lock,
                created=tuple(created),
                kept_here=complete and not resumed,
            )
            if not resumed:
                folder._write_marker("in_progress")
    except BaseException as exc:
        # The first error stands; the folder goes back to what it was.
        undone = True
        with signals_deferred():
            try:
                if folder is not None and not folder.resumed:
                    folder.abandon()
                elif folder is None:
                    _recover(out)  # a move aside cut by the error
                    for made in created:
                        made.rmdir()  # only when empty
            except Exception:
                undone = False
        os.close(lock)
        if isinstance(exc, OSError):  # a full disk, a read-only folder: say where
            text = os_error_text(exc)
            if not undone:
                state = (
                    f"undoing it failed too: part of the study may be in {str(out / REPLACED)!r}, "
                    "and the next 'spinestab study' on the folder, once it can write there, "
                    "moves it back"
                )
            else:
                state = "nothing was written" if created else "it is as it was"
            raise OutputError(
                f"cannot claim the study folder {str(out)!r}: {text}; {state}"
            ) from exc
        raise
    return folder


def _check_claim(out: Path, fingerprint: str, *, resume: bool, overwrite: bool) -> dict | None:
    """The marker of the study in ``out`` (None for an empty folder), once the folder may
    be used as asked; :class:`InputError` saying why not otherwise."""
    if not any(out.iterdir()):
        return None
    marker = _read(out)
    if marker is None:
        raise InputError(
            f"--out {str(out)!r} exists and is not a spinestab study folder; "
            "spinestab does not touch it: choose another folder"
        )
    foreign = _foreign(out)
    if foreign:
        raise InputError(
            f"--out {str(out)!r} holds files a study did not write "
            f"({', '.join(foreign[:5])}); spinestab does not touch it"
        )
    same = marker.get("fingerprint") == fingerprint
    status = marker.get("status")
    if resume and not overwrite:
        if not same:
            raise InputError(
                f"--resume: the study in {str(out)!r} has another design or scenario "
                "than this one; use the same scenario file, or --overwrite to start again"
            )
    elif not overwrite:
        hint = (
            "continue it with --resume, or --overwrite to start again"
            if status == "in_progress"
            else "pass --overwrite to replace it"
        )
        what = "a study in progress" if status == "in_progress" else f"a {status} study"
        raise InputError(f"--out {str(out)!r} holds {what}; {hint}")
    return marker


def _replace(out: Path, *, complete: bool) -> None:
    """Clear ``out`` (checked: nothing but a study's entries) for a new study. A complete
    study moves into :data:`REPLACED` (an older one kept there goes: this one is newer); a
    study in progress is removed, and a complete one it replaced stays kept."""
    kept = out / REPLACED
    if complete:
        if kept.is_dir():
            _remove(kept, out)
        kept.mkdir()
        _move_study(out, kept, marker_last=True)
    else:
        _remove_own(out)


# ------------------------------------------------------------------------------ zarr


def create_store(
    path: Path,
    *,
    design,
    groups: tuple[str, ...],
    measures: tuple[str, ...],
    attrs: dict,
    trajectory_time: np.ndarray | None = None,
    feedforward: bool = False,
) -> None:
    """Create the whole store: parameters written, measures NaN, no batch done."""
    import dask.array as da
    import xarray as xr

    n, bs, G = design.n_runs, design.batch_size, len(groups)
    data: dict = {}
    encoding: dict[str, dict] = {}
    for name, col in design.columns().items():
        data[name] = xr.Variable(("run",), col, {"units": _unit(name)})
        encoding[name] = {"chunks": (bs,)}
    for name in measures:
        data[name] = xr.Variable(
            ("run",),
            da.full(n, np.nan, chunks=bs),
            {"units": _measure_unit(name)},
        )
        encoding[name] = {"chunks": (bs,)}
    data["peak_feedback"] = xr.Variable(
        ("run", "group"),
        da.full((n, G), np.nan, chunks=(bs, G)),
        {"units": "1", "long_name": "largest feedback activation of the group's muscles"},
    )
    encoding["peak_feedback"] = {"chunks": (bs, G)}
    data["finite"] = xr.Variable(("run",), da.zeros(n, dtype=bool, chunks=bs))
    encoding["finite"] = {"chunks": (bs,)}
    if feedforward:  # each run solves its own feed-forward
        data["feedforward_ok"] = xr.Variable(("run",), da.zeros(n, dtype=bool, chunks=bs))
        encoding["feedforward_ok"] = {"chunks": (bs,)}
    coords: dict = {"run": np.arange(n), "group": list(groups)}
    if trajectory_time is not None:
        ns = trajectory_time.shape[0]
        coords["sample_time_s"] = ("sample", trajectory_time)
        data["position_error"] = xr.Variable(
            ("run", "sample"), da.full((n, ns), np.nan, chunks=(bs, ns)), {"units": "deg"}
        )
        encoding["position_error"] = {"chunks": (bs, ns)}
    data["batch_done"] = xr.Variable(("batch",), np.zeros(design.n_batches, dtype=bool))
    encoding["batch_done"] = {"chunks": (1,)}
    ds = xr.Dataset(data, coords=coords, attrs=attrs)
    # Zarr format 2: format 3 has no fixed-length strings (the group names) nor consolidated
    # metadata yet. compute=False: the metadata, the coordinates and the numpy variables
    # (parameters, batch_done) are written now; the NaN measures stay unwritten chunks.
    # Written aside and renamed into place: an interruption while creating leaves no store
    # (the next start, or --resume, creates it again), never a store without its metadata.
    # Leftovers of interrupted creations are removed (the caller holds the folder's lock).
    for old in path.parent.glob(f".{path.name}.*.tmp"):
        shutil.rmtree(old)
    # Signals wait as in write_batch (zarr's writes are not cut in its I/O thread); one that
    # came during the write is raised when it ends, and the store written aside goes with it.
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with signals_deferred():
            ds.to_zarr(
                tmp, mode="w", compute=False, encoding=encoding, consolidated=True, zarr_format=2
            )
        if path.exists():  # a store whose creation was interrupted is replaced
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _measure_unit(name: str) -> str:
    if name.endswith("_N"):
        return "N"
    return "deg/s" if "velocity" in name else "deg"


def _unit(name: str) -> str:
    if name.startswith("delay_ms"):
        return "ms"
    if name.endswith("_Nm"):
        return "N m"
    if name.endswith("_MPa"):
        return "MPa"
    if name.endswith("_deg"):
        return "deg"
    if name.endswith("_s"):
        return "s"
    return "1"


def done_batches(path: Path) -> np.ndarray:
    """``batch_done`` of the store, (n_batches,) bool."""
    import xarray as xr

    # chunks=None: numpy, not dask, so that nothing here is sent to a cluster a caller's
    # dask configuration may name.
    with xr.open_zarr(path, consolidated=True, chunks=None) as ds:
        return np.asarray(ds["batch_done"].values, dtype=bool)


def write_batch(path: Path, b: int, sl: slice, result: dict[str, np.ndarray]) -> None:
    """Write the region of batch ``b`` (runs ``sl``), then mark the batch done.

    A SIGINT or SIGTERM during the write is held until the batch is marked done
    (:func:`spinestab.io.folders.signals_deferred`): cut in the middle, zarr's writes went
    on in its I/O thread while the interpreter shut down, and the interrupted command
    printed their failure ("cannot schedule new futures after shutdown") with a traceback.
    """
    import xarray as xr

    with signals_deferred():
        data = {}
        for name, v in result.items():
            if name in ("kernel_s", "batch_s"):
                continue
            dims = (
                ("run",)
                if v.ndim == 1
                else ("run", "group" if name == "peak_feedback" else "sample")
            )
            data[name] = (dims, v)
        xr.Dataset(data).to_zarr(path, region={"run": sl}, mode="r+")
        xr.Dataset({"batch_done": (("batch",), np.array([True]))}).to_zarr(
            path, region={"batch": slice(b, b + 1)}, mode="r+"
        )


def set_attrs(path: Path, attrs: dict) -> None:
    """Update the store's attributes (timings at the end); signals wait as in
    :func:`write_batch`."""
    import zarr

    with signals_deferred():
        group = zarr.open_group(str(path), mode="r+")
        group.attrs.update(attrs)
        zarr.consolidate_metadata(str(path), zarr_format=2)
