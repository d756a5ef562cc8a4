"""Summaries of a study store for people: quantiles of each measure and the sensitivity of
each measure to each parameter, as CSV and Markdown, and the arrays the figures draw
(:func:`spinestab.plot.save_study_figures`), all of fixed size whatever the number of runs.

Sensitivity, two ways, both from the runs as given (no particular sampling plan):

* Spearman's rank correlation of a measure with a parameter over the finite runs
  (Spearman 1904; :func:`scipy.stats.spearmanr`): the direction and strength of a
  monotone effect, invariant to monotone transforms of either variable;
* the first-order sensitivity index ``S1 = Var(E[Y | X_i]) / Var(Y)`` by the given-data
  estimator of Plischke, Borgonovo & Smith (2013, Eur. J. Oper. Res. 226: 536-550): the
  runs are split into M equal-count classes of ``X_i`` and ``Var(E[Y | X_i])`` is the
  variance of the class means; it also sees effects that are not monotone (the gain's
  optimum of Case 2). For independent parameters (every Monte-Carlo design here) it
  estimates Sobol's first-order index; its bias is about (M - 1) / n, with
  ``M = min(50, sqrt(n))``.

And, for a Saltelli design (``sampling = "saltelli"``: the runs are the blocks A, B,
AB_1 ... AB_d of n rows, :func:`spinestab.study.design.saltelli_unit`), Sobol' first-order
and total indices of every measure (:func:`sobol_from_runs`), by
:func:`scipy.stats.sobol_indices` (the estimators of Saltelli et al. 2010 for S1 and of
Jansen 1999 for ST) with bootstrap confidence intervals (BCa, its ``bootstrap()``). A
measure with any run that is not finite gets NaN indices and a note saying how many runs
and which (the estimators pair the rows of A, B and AB_i, so a run cannot be dropped
alone); so does a constant measure.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats

from spinestab.study.batches import MEASURES

__all__ = [
    "QUANTILES",
    "SobolIndices",
    "StudySummary",
    "first_order_index",
    "sobol_from_runs",
    "sobol_from_store",
    "summarize",
    "write_summary",
]

#: Probabilities of the quantile table.
QUANTILES = (0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99)
#: Confidence level and resamples of the bootstrap intervals of the Sobol' indices (the
#: defaults of :meth:`scipy.stats._sensitivity_analysis.SobolResult.bootstrap`).
SOBOL_CONFIDENCE = 0.95
SOBOL_RESAMPLES = 999
#: Points of the ECDF curves and bins of the histograms and parameter maps.
_ECDF_POINTS = 1001
_BINS = 60
_MIN_BIN = 20


@dataclass(frozen=True)
class SobolIndices:
    """Sobol' indices of every measure from a Saltelli design.

    Attributes
    ----------
    n : the base sample (rows of A, B and each AB_i).
    parameters, measures : the axes of the arrays.
    first, total : (d, s) first-order and total indices (NaN for a measure in ``notes``).
    first_low, first_high, total_low, total_high : (d, s) bounds of the bootstrap
        confidence intervals at ``confidence``.
    confidence : level of the intervals.
    notes : measure -> why its indices are NaN, or what the bootstrap warned of.
    """

    n: int
    parameters: tuple[str, ...]
    measures: tuple[str, ...]
    first: np.ndarray
    total: np.ndarray
    first_low: np.ndarray
    first_high: np.ndarray
    total_low: np.ndarray
    total_high: np.ndarray
    confidence: float
    notes: dict


def sobol_from_runs(
    y: np.ndarray,
    n: int,
    parameters: tuple[str, ...],
    measures: tuple[str, ...],
    *,
    valid: np.ndarray | None = None,
    seed: int = 0,
    confidence: float = SOBOL_CONFIDENCE,
    resamples: int = SOBOL_RESAMPLES,
) -> SobolIndices:
    """Sobol' indices of the outputs ``y`` (n (d + 2), s) of a Saltelli design's runs in
    design order (blocks A, B, AB_1 ... AB_d of ``n`` rows;
    :func:`spinestab.study.design.saltelli_unit`), by :func:`scipy.stats.sobol_indices`
    and its bootstrap.

    ``valid`` (n (d + 2),) marks the runs to trust (default: every run); a measure with an
    invalid or non-finite run gets NaN indices and a note, as does a constant one. The
    bootstrap draws from numpy's global generator (scipy's ``bootstrap()`` takes no
    seed): it is seeded with ``seed`` for the call and restored after, so that the
    intervals are reproducible.
    """
    d, s = len(parameters), len(measures)
    y = np.asarray(y, dtype=float).reshape(n * (d + 2), s)
    ok = np.ones(y.shape[0], bool) if valid is None else np.asarray(valid, bool)
    shape = (d, s)
    out = {k: np.full(shape, np.nan) for k in ("S1", "ST", "S1l", "S1h", "STl", "STh")}
    notes: dict[str, str] = {}
    use = []
    for j, m in enumerate(measures):
        bad = np.flatnonzero(~(ok & np.isfinite(y[:, j])))
        if bad.size:
            shown = ", ".join(map(str, bad[:5])) + (", ..." if bad.size > 5 else "")
            notes[m] = (
                f"{bad.size} of {y.shape[0]} runs not finite (runs {shown}): indices not "
                "computed (each run pairs with rows of the other blocks; none is dropped)"
            )
        elif np.ptp(y[: 2 * n, j]) == 0:
            notes[m] = "constant over A and B: no variance to share out"
        else:
            use.append(j)
    if use:
        f = y[:, use].T  # (s', runs)
        func = {
            "f_A": f[:, :n],
            "f_B": f[:, n : 2 * n],
            "f_AB": f[:, 2 * n :].reshape(len(use), d, n).transpose(1, 0, 2),
        }
        res = stats.sobol_indices(func=func, n=n)
        # scipy's bootstrap() takes no seed and draws from the legacy global generator.
        state = np.random.get_state()  # noqa: NPY002
        np.random.seed(seed)  # noqa: NPY002
        try:
            # BCa warns (and gives NaN bounds) where the bootstrap distribution is
            # degenerate: an index that is the same in every resample, e.g. a parameter
            # with no effect at all (f_AB_i = f_A). Those bounds are named in the notes.
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                boot = res.bootstrap(confidence_level=confidence, n_resamples=resamples)
        finally:
            np.random.set_state(state)  # noqa: NPY002

        def per_parameter(v):  # scipy gives (s', d), squeezed for one output
            return np.reshape(v, (len(use), d)).T

        out["S1"][:, use] = per_parameter(res.first_order)
        out["ST"][:, use] = per_parameter(res.total_order)
        out["S1l"][:, use] = per_parameter(boot.first_order.confidence_interval.low)
        out["S1h"][:, use] = per_parameter(boot.first_order.confidence_interval.high)
        out["STl"][:, use] = per_parameter(boot.total_order.confidence_interval.low)
        out["STh"][:, use] = per_parameter(boot.total_order.confidence_interval.high)
        for j in use:
            flat = ~np.isfinite(out["S1l"][:, j]) | ~np.isfinite(out["STl"][:, j])
            if flat.any():
                which = ", ".join(p for p, f in zip(parameters, flat) if f)
                notes[measures[j]] = (
                    f"no bootstrap interval for {which}: the index is the same in every "
                    "resample (degenerate bootstrap distribution, e.g. no effect at all)"
                )
    return SobolIndices(
        n=n,
        parameters=tuple(parameters),
        measures=tuple(measures),
        first=out["S1"],
        total=out["ST"],
        first_low=out["S1l"],
        first_high=out["S1h"],
        total_low=out["STl"],
        total_high=out["STh"],
        confidence=confidence,
        notes=notes,
    )


def sobol_from_store(store: Path) -> SobolIndices | None:
    """The Sobol' indices of every measure of a Saltelli study store (None for any other
    design), from its runs and the layout its attributes record."""
    import xarray as xr

    with xr.open_zarr(store, chunks=None) as ds:
        n = int(ds.attrs.get("saltelli_n", 0))
        if n <= 0:
            return None
        params = tuple(ds.attrs["parameters"])
        seed = int(ds.attrs.get("seed", 0))
        finite = np.asarray(ds["finite"].values, dtype=bool)
        measures = _store_measures(ds.attrs)[0]
        y = np.column_stack([np.asarray(ds[m].values, dtype=float) for m in measures])
    return sobol_from_runs(y, n, params, measures, valid=finite, seed=max(seed, 0))


def _store_measures(attrs) -> tuple[tuple[str, ...], str, tuple[str, ...]]:
    """The measures of a store, the one its maps draw and those its figures show, from its
    attributes (a store written before they were recorded: the single joint's)."""
    measures = tuple(attrs.get("measures", MEASURES))
    headline = str(attrs.get("headline_measure", "end_position_error_deg"))
    return measures, headline, tuple(attrs.get("figure_measures", measures))


@dataclass(frozen=True)
class StudySummary:
    """Fixed-size digests of a study store (any number of runs).

    Attributes
    ----------
    scenario, n_runs, n_finite, parameters, measures : what was studied.
    quantiles : measure -> (len(QUANTILES),) over the finite runs (NaN when none).
    mean, sd, minimum, maximum : measure -> float over the finite runs.
    rank_correlation : (n_parameters, n_measures) Spearman coefficients (NaN when a column
        is constant).
    first_order : (n_parameters, n_measures) first-order indices (:func:`first_order_index`).
    ecdf : measure -> (x, p) the empirical distribution at :data:`_ECDF_POINTS` levels.
    histogram : measure -> (edges, counts).
    maps : parameter -> (x edges, y edges, counts, bin medians) of the ``headline``
        measure against the parameter (medians of bins with fewer than 20 runs are NaN).
    grid : for a grid design varying two parameters: (names, x, y, the ``headline``
        measure (len(y), len(x))); else None.
    units : variable -> unit.
    sobol : Sobol' indices of a Saltelli design (:func:`sobol_from_runs`), else None.
    headline : the measure of ``maps`` and ``grid``.
    figure_measures : the measures the figures show (all for a single-joint study; the
        peak position error and compression of every level for a chain study).
    """

    scenario: str
    n_runs: int
    n_finite: int
    parameters: tuple[str, ...]
    measures: tuple[str, ...]
    quantiles: dict
    mean: dict
    sd: dict
    minimum: dict
    maximum: dict
    rank_correlation: np.ndarray
    first_order: np.ndarray
    ecdf: dict
    histogram: dict
    maps: dict
    grid: tuple | None
    units: dict
    sobol: SobolIndices | None = None
    headline: str = "end_position_error_deg"
    figure_measures: tuple[str, ...] = ()


def first_order_index(x: np.ndarray, y: np.ndarray, classes: int | None = None) -> float:
    """First-order sensitivity index of ``y`` to ``x`` from given data: the variance of the
    means of ``y`` over equal-count classes of ``x``, over the variance of ``y``
    (Plischke et al. 2013); NaN when ``x`` or ``y`` is constant."""
    n = x.size
    if n < 4 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    m = classes or max(2, min(50, int(np.sqrt(n))))
    order = np.argsort(x, kind="stable")
    parts = np.array_split(y[order], m)
    means = np.array([p.mean() for p in parts])
    sizes = np.array([p.size for p in parts])
    mu = y.mean()
    return float(np.sum(sizes * (means - mu) ** 2) / np.sum((y - mu) ** 2))


def summarize(store: Path) -> StudySummary:
    """Digest a complete study store."""
    import xarray as xr

    with xr.open_zarr(store, chunks=None) as ds:  # numpy: read here, on no cluster
        params = tuple(ds.attrs["parameters"])
        finite = np.asarray(ds["finite"].values, dtype=bool)
        P = {p: np.asarray(ds[p].values) for p in params}
        measures, headline, shown = _store_measures(ds.attrs)
        M = {m: np.asarray(ds[m].values) for m in measures}
        units = {k: ds[k].attrs.get("units", "") for k in (*params, *measures)}
        grid_shape = tuple(ds.attrs.get("grid_shape", []))
        name = str(ds.attrs.get("title", ""))
    n = finite.size
    quant, mean, sd, lo, hi, ecdf, hist = {}, {}, {}, {}, {}, {}, {}
    levels = np.linspace(0.0, 1.0, _ECDF_POINTS)
    for m, v in M.items():
        x = v[finite]
        if x.size == 0:
            quant[m] = np.full(len(QUANTILES), np.nan)
            mean[m] = sd[m] = lo[m] = hi[m] = float("nan")
            continue
        quant[m] = np.quantile(x, QUANTILES)
        mean[m], sd[m] = float(x.mean()), float(x.std())
        lo[m], hi[m] = float(x.min()), float(x.max())
        ecdf[m] = (np.quantile(x, levels), levels)
        counts, edges = np.histogram(x, bins=_BINS)
        hist[m] = (edges, counts)
    rho = np.full((len(params), len(measures)), np.nan)
    s1 = np.full((len(params), len(measures)), np.nan)
    for i, p in enumerate(params):
        for j, m in enumerate(measures):
            x, y = P[p][finite], M[m][finite]
            if x.size > 2 and np.ptp(x) > 0 and np.ptp(y) > 0:
                rho[i, j] = stats.spearmanr(x, y).statistic
                s1[i, j] = first_order_index(x, y)
    maps = {}
    y_all = M[headline][finite]
    for p in params:
        x = P[p][finite]
        if x.size == 0 or np.ptp(x) == 0:
            continue
        counts, xe, ye = np.histogram2d(x, y_all, bins=_BINS)
        which = np.clip(np.digitize(x, xe) - 1, 0, _BINS - 1)
        # The median of a bin of fewer than _MIN_BIN runs is noise, not a trend: not drawn.
        med = np.array(
            [
                np.median(y_all[which == k]) if np.sum(which == k) >= _MIN_BIN else np.nan
                for k in range(_BINS)
            ]
        )
        maps[p] = (xe, ye, counts, med)
    grid = None
    if len(grid_shape) == 2 and len(params) == 2 and n == grid_shape[0] * grid_shape[1]:
        # itertools.product order: the second list varies fastest.
        e = M[headline].reshape(grid_shape)
        xs = P[params[1]].reshape(grid_shape)[0]
        ys = P[params[0]].reshape(grid_shape)[:, 0]
        grid = ((params[1], params[0]), xs, ys, e)
    return StudySummary(
        scenario=name,
        n_runs=n,
        n_finite=int(finite.sum()),
        parameters=params,
        measures=measures,
        headline=headline,
        figure_measures=shown,
        quantiles=quant,
        mean=mean,
        sd=sd,
        minimum=lo,
        maximum=hi,
        rank_correlation=rho,
        first_order=s1,
        ecdf=ecdf,
        histogram=hist,
        maps=maps,
        grid=grid,
        units=units,
        sobol=sobol_from_store(store),
    )


def write_summary(s: StudySummary, folder: Path) -> list[Path]:
    """Write ``summary.csv`` (one row per measure: n, mean, sd, min, quantiles, max),
    ``sensitivity.csv`` (per parameter and measure: rank correlation and first-order index)
    and ``summary.md`` (the tables)."""
    folder = Path(folder)
    qnames = [f"q{int(round(q * 100)):02d}" for q in QUANTILES]
    head = ["measure", "unit", "n_finite", "mean", "sd", "min", *qnames, "max"]
    rows = []
    for m in s.measures:
        vals = [s.mean[m], s.sd[m], s.minimum[m], *s.quantiles[m], s.maximum[m]]
        rows.append([m, s.units[m], str(s.n_finite), *(f"{v:.6g}" for v in vals)])
    (folder / "summary.csv").write_text(
        "\n".join(",".join(r) for r in [head, *rows]) + "\n", encoding="utf-8"
    )
    shead = ["parameter", *s.measures]
    srows = [[p, *(f"{v:.4f}" for v in s.rank_correlation[i])] for i, p in enumerate(s.parameters)]
    frows = [[p, *(f"{v:.4f}" for v in s.first_order[i])] for i, p in enumerate(s.parameters)]
    chead = ["parameter", "measure", "spearman_rho", "first_order_index"]
    crows = [
        [p, m, f"{s.rank_correlation[i, j]:.6g}", f"{s.first_order[i, j]:.6g}"]
        for i, p in enumerate(s.parameters)
        for j, m in enumerate(s.measures)
    ]
    (folder / "sensitivity.csv").write_text(
        "\n".join(",".join(r) for r in [chead, *crows]) + "\n", encoding="utf-8"
    )

    def md(h, rs):
        return "\n".join(
            [
                "| " + " | ".join(h) + " |",
                "|" + "---|" * len(h),
                *("| " + " | ".join(r) + " |" for r in rs),
            ]
        )

    text = [
        f"# {s.scenario}",
        "",
        f"{s.n_runs} runs, {s.n_finite} finite. Measures over the finite runs "
        "(errors in degrees, loads in newtons; quantiles q01 ... q99).",
        "",
        md(head, rows),
        "",
        "## Sensitivity: Spearman rank correlation of each measure with each parameter",
        "",
        md(shead, srows),
        "",
        "## Sensitivity: first-order index Var(E[measure | parameter]) / Var(measure)",
        "",
        "Given-data estimator (Plischke et al. 2013), equal-count classes of the parameter; "
        "it also sees effects that are not monotone.",
        "",
        md(shead, frows),
        "",
    ]
    written = [folder / "summary.csv", folder / "sensitivity.csv", folder / "summary.md"]
    if s.sobol is not None:
        text += _write_sobol(s.sobol, folder, md)
        written.insert(2, folder / "sobol.csv")
    (folder / "summary.md").write_text("\n".join(text), encoding="utf-8")
    return written


def _write_sobol(so: SobolIndices, folder: Path, md) -> list[str]:
    """Write ``sobol.csv``; return the lines of its section of ``summary.md``."""
    head = [
        "parameter",
        "measure",
        "first_order",
        "first_order_low",
        "first_order_high",
        "total_order",
        "total_order_low",
        "total_order_high",
    ]
    rows = [
        [
            p,
            m,
            *(
                f"{a[i, j]:.6g}"
                for a in (
                    so.first,
                    so.first_low,
                    so.first_high,
                    so.total,
                    so.total_low,
                    so.total_high,
                )
            ),
        ]
        for i, p in enumerate(so.parameters)
        for j, m in enumerate(so.measures)
    ]
    (folder / "sobol.csv").write_text(
        "\n".join(",".join(r) for r in [head, *rows]) + "\n", encoding="utf-8"
    )

    def cell(v, lo, hi):
        return "–" if not np.isfinite(v) else f"{v:.3f} [{lo:.3f}, {hi:.3f}]"

    shead = ["parameter", *so.measures]
    d = len(so.parameters)
    s1 = [
        [
            p,
            *(
                cell(so.first[i, j], so.first_low[i, j], so.first_high[i, j])
                for j in range(len(so.measures))
            ),
        ]
        for i, p in enumerate(so.parameters)
    ]
    st = [
        [
            p,
            *(
                cell(so.total[i, j], so.total_low[i, j], so.total_high[i, j])
                for j in range(len(so.measures))
            ),
        ]
        for i, p in enumerate(so.parameters)
    ]
    pct = int(round(100 * so.confidence))
    lines = [
        "## Sensitivity: Sobol' indices (Saltelli design)",
        "",
        f"Base sample n = {so.n}, {so.n * (d + 2)} runs (A, B and one AB_i per parameter); "
        "scipy.stats.sobol_indices (first order: Saltelli et al. 2010; total: Jansen 1999), "
        f"{pct} % bootstrap confidence intervals (BCa) in brackets.",
        "",
    ]
    for m, why in so.notes.items():
        lines.append(f"* {m}: {why}")
    if so.notes:
        lines.append("")
    lines += [
        "### First-order index S1",
        "",
        md(shead, s1),
        "",
        "### Total index ST",
        "",
        md(shead, st),
        "",
    ]
    return lines
