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
never touched. A lock on the marker keeps two processes from writing one study.
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import json
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spinestab.errors import InputError, OutputError
from spinestab.io.folders import STUDY_MARKER, check_output_name, signals_deferred

__all__ = ["MARKER", "STORE", "StudyFolder", "claim_folder"]

#: Marker of a study folder spinestab created.
MARKER = STUDY_MARKER
#: The zarr store inside a study folder.
STORE = "study.zarr"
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
#: Top-level temporaries a study writes: its marker's and its store's while created.
_OWN_TEMPORARY = re.compile(r"^(\.spinestab-study\.json\.tmp|\.study\.zarr\.\d+\.tmp)$")
#: What zarr v2 writes in an array's folder: its metadata and chunk keys ("." between the
#: dimensions' indices), each also as the ``<key>.<uuid hex>.partial`` a write interrupted
#: by SIGKILL leaves (zarr writes a file aside and renames it).
_ARRAY_ENTRY = re.compile(r"^(\.zarray|\.zattrs|\d+(\.\d+)*)(\.[0-9a-f]{32}\.partial)?$")
#: What it writes at the top of the store.
_STORE_ENTRY = re.compile(r"^(\.zgroup|\.zattrs|\.zmetadata)(\.[0-9a-f]{32}\.partial)?$")


def _foreign(out: Path) -> list[str]:
    """Entries of a study folder that a study does not write, as paths relative to it: at
    the top, in ``figures/`` and in the store (a consolidated zarr v2 group of arrays)."""
    bad = [
        p.name
        for p in sorted(out.iterdir())
        if p.name not in _OWN and not _OWN_TEMPORARY.match(p.name)
    ]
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

    @property
    def store(self) -> Path:
        return self.path / STORE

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
        tmp = self.path / f".{MARKER}.tmp"
        tmp.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
        os.replace(tmp, self.path / MARKER)

    def complete(self) -> None:
        """Mark the study complete."""
        self._write_marker("complete")

    def abandon(self) -> None:
        """Remove what this study wrote (its marker, store, scenario, temporaries), and the
        folders the claim made once empty: a study that ran no batch leaves nothing behind.
        Anything else in the folder (a file the user put there meanwhile) stays, with the
        folder. Call while the folder is held, before :meth:`release`; only for a folder
        that was not resumed (a resumed one holds batches of an earlier run)."""
        if self.resumed:
            raise RuntimeError("a resumed study folder holds earlier batches: not abandoned")
        foreign = _foreign(self.path)
        for p in self.path.iterdir():
            ours = p.name in _OWN or _OWN_TEMPORARY.match(p.name)
            if not ours or any(f == p.name or f.startswith(f"{p.name}/") for f in foreign):
                continue
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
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
    * a complete study folder: replaced with ``overwrite``; with ``resume`` of the same
      design it is returned as is (nothing left to run);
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
    marker = _read(out) if out.is_dir() else None
    if out.is_dir() and any(out.iterdir()):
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
    resumed = bool(marker) and resume and not overwrite
    if marker is not None and not resumed:
        # Replace a study spinestab wrote (checked above: nothing else is in the folder).
        for p in out.iterdir():
            if p.name == MARKER:
                continue
            shutil.rmtree(p) if p.is_dir() else p.unlink()
    folder = StudyFolder(out, fingerprint, resumed, lock, created=tuple(created))
    if not resumed:
        folder._write_marker("in_progress")
    return folder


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
