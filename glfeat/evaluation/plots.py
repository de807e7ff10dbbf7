"""Figures of the benchmarks: MMA against the pixel threshold for every method of an HPatches run
(:func:`plot_mma`), MMA@t against extraction speed for the same run (:func:`plot_speed_accuracy`), and images/s for
every method of an extraction-speed run (:func:`plot_speed`).

matplotlib is imported on first use (``pip install matplotlib``; it is no dependency of the library). The figures
are drawn on the Agg canvas without pyplot, so nothing global changes; the suffix of the output picks the format.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

#: Output formats, by file suffix.
SUFFIXES = (".png", ".svg", ".pdf")
#: What a category prefix of a sequence name stands for (HPatches: i_* illumination, v_* viewpoint).
PREFIX_NAMES = {"i": "illumination", "v": "viewpoint"}


def _matplotlib():
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:
        raise ImportError("benchmark figures need matplotlib: pip install matplotlib") from err
    return Figure, FigureCanvasAgg


def check_output(out: str | os.PathLike) -> Path:
    """``out`` as a Path when a figure can be written there (call it before a long run).

    Raises:
        ValueError: an unknown suffix. ImportError: matplotlib is not installed.
    """
    _matplotlib()
    out = Path(out)
    if out.suffix.lower() not in SUFFIXES:
        raise ValueError(f"a figure's file name ends with one of {', '.join(SUFFIXES)}, got {out.name!r}")
    return out


def _figure(width_in: float, height_in: float):
    figure, canvas = _matplotlib()
    fig = figure(figsize=(width_in, height_in), dpi=100, layout="constrained")
    canvas(fig)
    return fig


def _save(fig, out: str | os.PathLike) -> Path:
    out = check_output(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, facecolor="white")
    return out


def _curve(summary: Mapping, thresholds: list[float]) -> list[float]:
    """Percentages of a summary's ``MMA`` (keys: the thresholds as strings, as in the JSON) at ``thresholds``."""
    mma = summary.get("MMA", {})
    out = []
    for t in thresholds:
        value = mma.get(str(t), mma.get(str(float(t))))
        out.append(float("nan") if value is None else 100.0 * value)
    return out


def plot_mma(results: Mapping, out: str | os.PathLike) -> Path:
    """MMA against the pixel threshold, one curve per method: overall, and per category prefix when the run has
    several (HPatches: illumination and viewpoint).

    Args:
        results: what :func:`glfeat.evaluation.evaluate_hpatches` returns, or its JSON file loaded.
        out: the figure file (``.png``, ``.svg`` or ``.pdf``).

    Returns:
        ``out``.
    """
    settings, methods = results["settings"], results["methods"]
    thresholds = list(settings["thresholds"])
    headline = settings.get("threshold")
    prefixes = sorted({p for m in methods.values() for p in m.get("by_prefix", {})})
    scopes = [("overall", None)]
    if len(prefixes) > 1:
        scopes += [(f"{PREFIX_NAMES[p]} ({p}_*)" if p in PREFIX_NAMES else f"{p}_*", p) for p in prefixes]
    fig = _figure(3.6 * len(scopes) + 1.2, 3.6)
    axes = fig.subplots(1, len(scopes), sharey=True, squeeze=False)[0]
    for ax, (label, prefix) in zip(axes, scopes, strict=True):
        pairs = None
        for name, method in methods.items():
            summary = method["overall"] if prefix is None else method.get("by_prefix", {}).get(prefix)
            if summary is None:
                continue
            pairs = summary.get("pairs", pairs)
            legend = name
            if headline is not None and prefix is None and summary.get("MMA@t") is not None:
                legend += f" ({100.0 * summary['MMA@t']:.1f}% at {headline:g} px)"
            ax.plot(thresholds, _curve(summary, thresholds), marker="o", markersize=3, linewidth=1.6, label=legend)
        ax.set_title(f"{label} ({pairs} pairs)" if pairs is not None else label, fontsize=10)
        ax.set_xlabel("threshold (pixels)")
        ax.set_xlim(min(thresholds), max(thresholds))
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("MMA (%)")
    axes[0].legend(fontsize=8, loc="lower right")
    return _save(fig, out)


def speed_accuracy_path(out: str | os.PathLike) -> Path:
    """Where :func:`plot_speed_accuracy` goes beside the MMA figure ``out``: ``x.png`` -> ``x-speed.png``."""
    out = Path(out)
    return out.with_name(f"{out.stem}-speed{out.suffix}")


def plot_speed_accuracy(results: Mapping, out: str | os.PathLike) -> Path:
    """MMA at the run's threshold against extraction speed (images/s, from each method's measured seconds per
    image in that run), one labelled point per method: overall, all pairs.

    Args:
        results: what :func:`glfeat.evaluation.evaluate_hpatches` returns, or its JSON file loaded.
        out: the figure file (``.png``, ``.svg`` or ``.pdf``).

    Returns:
        ``out``.
    """
    settings, methods = results["settings"], results["methods"]
    headline = settings.get("threshold")
    fig = _figure(5.6, 4.0)
    ax = fig.subplots()
    for name, method in methods.items():
        seconds, mma = method.get("extract_seconds_per_image"), method["overall"].get("MMA@t")
        if not seconds or mma is None:
            continue
        ax.scatter([1.0 / seconds], [100.0 * mma], s=36, zorder=3)
        ax.annotate(name, (1.0 / seconds, 100.0 * mma), textcoords="offset points", xytext=(5, 4), fontsize=9)
    ax.set_xlabel("extraction speed (images/s, this run)")
    ax.set_ylabel(f"MMA@{headline:g} (%)" if headline is not None else "MMA (%)")
    ax.set_xlim(left=0)
    ax.grid(alpha=0.3)
    pairs = next(iter(methods.values()))["overall"].get("pairs") if methods else None
    ax.set_title(f"HPatches, {pairs} pairs: accuracy against speed" if pairs else "accuracy against speed", fontsize=10)
    return _save(fig, out)


def plot_speed(tables: Mapping[str, Mapping[str, float]], out: str | os.PathLike, title: str | None = None) -> Path:
    """Images/s of every method as horizontal bars, one group of bars per setting (e.g. latency and throughput).

    Args:
        tables: setting -> {method: images per second}; a method missing from a setting gets no bar there.
        out: the figure file (``.png``, ``.svg`` or ``.pdf``).
        title: above the bars (e.g. the device, threads and image size).

    Returns:
        ``out``.
    """
    settings = [s for s, t in tables.items() if t]
    methods = list(dict.fromkeys(m for s in settings for m in tables[s]))
    bar = 0.8 / max(1, len(settings))
    fig = _figure(8.0, 1.0 + 0.3 * len(methods) * max(1, len(settings)) ** 0.5)
    ax = fig.subplots()
    top = max((v for s in settings for v in tables[s].values()), default=1.0)
    for k, setting in enumerate(settings):
        rows = [(i, tables[setting][m]) for i, m in enumerate(methods) if m in tables[setting]]
        ys = [i + (k - (len(settings) - 1) / 2) * bar for i, _ in rows]
        values = [v for _, v in rows]
        ax.barh(ys, values, height=bar * 0.9, label=setting)
        for y, v in zip(ys, values, strict=True):
            ax.text(v + top * 0.01, y, f"{v:.1f}", va="center", fontsize=7)
    ax.set_yticks(range(len(methods)), methods, fontsize=8)
    ax.invert_yaxis()
    ax.set_xlim(0, top * 1.12)
    ax.set_xlabel("images/s (higher is faster)")
    ax.grid(axis="x", alpha=0.3)
    if len(settings) > 1:
        fig.legend(fontsize=8, loc="outside lower center", ncol=len(settings), frameon=False)
    if title:
        fig.suptitle(title, fontsize=9)
    return _save(fig, out)
