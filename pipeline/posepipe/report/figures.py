"""Figures of the report (matplotlib, Agg backend, PNG bytes).

Each function returns PNG bytes or None when there is nothing to draw. PNGs carry no date
or software metadata, so the same inputs give the same bytes.

Convention: angles in degrees; errors are geodesic angles in degrees (see
    :mod:`posepipe.evaluation.metrics`); the azimuth plot is polar with the true azimuth as the angle and
    ``180 + (predicted - true)`` wrapped to (-180, 180] as the radius, so the circle of radius
    180 is a perfect prediction and the centre / rim are predictions off by 180 degrees.
"""

from __future__ import annotations

import io

import numpy as np

from posepipe.pascal3d.layout import class_order, short_name


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


# a plot of more series than this gets its legend outside the axes, in columns of
# LEGEND_ROWS entries, so that the legend never hides the data (the benchmark's report has 30 runs)
LEGEND_INSIDE = 8
LEGEND_ROWS = 16
LINE_STYLES = ("-", "--", ":", "-.")
BAR_HATCHES = ("", "//", "..", "xx")  # the bars' counterpart of LINE_STYLES


def _distinct_lines(ax) -> None:
    """Colours x line styles for the axes' lines: 10 colours, then the next style, so that the
    first 40 lines all differ (matplotlib's default repeats its colours after 10)."""
    from matplotlib import cycler

    plt = _pyplot()
    ax.set_prop_cycle(cycler(linestyle=LINE_STYLES) * cycler(color=plt.get_cmap("tab10").colors))


def _bar_styles(count: int) -> list[dict]:
    """Face colour and hatch of each bar series: series i has the colour of line i of
    :func:`_distinct_lines` and a hatch for its line style, so that a run looks the same in the
    bars and the lines of one figure (and across figures)."""
    plt = _pyplot()
    colours = plt.get_cmap("tab10").colors
    return [{"color": colours[i % len(colours)], "hatch": BAR_HATCHES[(i // len(colours)) % len(BAR_HATCHES)]}
            for i in range(count)]


def _legend(ax, count: int, fontsize: str = "small", fig=None, **inside) -> None:
    """The legend of ``ax``'s series inside the axes for a few series, else outside on the right
    (see LEGEND_INSIDE): beside ``ax``, or with ``fig`` (a constrained layout) one figure legend
    beside all its panels."""
    if count <= LEGEND_INSIDE:
        ax.legend(fontsize=fontsize, **inside)
    elif fig is not None:
        fig.legend(*ax.get_legend_handles_labels(), loc="outside right upper", fontsize=fontsize,
                   ncol=-(-count // LEGEND_ROWS))
    else:
        ax.legend(fontsize=fontsize, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0,
                  ncol=-(-count // LEGEND_ROWS))


def _png(fig, dpi: int) -> bytes:
    plt = _pyplot()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, metadata={"Software": None}, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def category_bars(series: list[tuple[str, dict]], metric: str, convention: str, dpi: int = 100) -> bytes | None:
    """Grouped bars of a metric per category with error bars (std over trials).

    ``series``: ``(label, metrics.json block)`` with ``per_class[cls][metric] = {"mean", "std"}``.
    """
    series = [(label, block) for label, block in series if block]
    if not series:
        return None
    plt = _pyplot()
    classes = class_order({c for _, b in series for c in (b.get("per_class") or {})})
    x = np.arange(len(classes) + 1)
    width = 0.8 / len(series)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.6 * len(x) * max(1, len(series)) ** 0.5 + 2), 3.6))
    for i, ((label, block), style) in enumerate(zip(series, _bar_styles(len(series)))):
        stats = [((block.get("per_class") or {}).get(c) or {}).get(metric) or {} for c in classes]
        stats.append((block.get("mean") or {}).get(metric) or {})
        means = [s.get("mean") if s.get("mean") is not None else np.nan for s in stats]
        stds = [s.get("std") if s.get("std") is not None else 0.0 for s in stats]
        ax.bar(x + (i - (len(series) - 1) / 2) * width, means, width, yerr=stds, capsize=2, label=label,
               **style)
    ax.set_xticks(x, [short_name(c) for c in classes] + ["mean"], rotation=45, ha="right")
    ax.set_ylabel(metric + (" (degrees)" if metric == "MedErr" else ""))
    ax.set_title(f"{metric} per category ({convention} convention), error bars: std over trials")
    _legend(ax, len(series), ncol=min(4, len(series)))
    ax.grid(axis="y", alpha=0.3)
    return _png(fig, dpi)


def error_cdf(series: list[tuple[str, np.ndarray]], convention: str, dpi: int = 100) -> bytes | None:
    """Cumulative distribution of angle errors (degrees) per model, all trials pooled."""
    series = [(label, np.asarray(e, float)) for label, e in series if e is not None and np.size(e)]
    if not series:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 3.8))
    _distinct_lines(ax)
    for label, errors in series:
        e = np.sort(np.where(np.isnan(errors), 180.0, errors))
        ax.plot(e, np.arange(1, e.size + 1) / e.size, label=label)
    ax.axvline(30.0, color="gray", linestyle="--", linewidth=1)
    ax.set_xlim(0, 180)
    ax.set_ylim(0, 1)
    ax.set_xlabel("geodesic error (degrees)")
    ax.set_ylabel("fraction of objects")
    ax.set_title(f"Cumulative distribution of errors ({convention} convention); dashed: pi/6")
    _legend(ax, len(series))
    ax.grid(alpha=0.3)
    return _png(fig, dpi)


def loss_curves(series: list[tuple[str, list[tuple[float, float]]]], dpi: int = 100) -> bytes | None:
    """Training loss against epoch (or step), one line per run and trial."""
    series = [(label, pts) for label, pts in series if pts]
    if not series:
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.0, 3.8))
    _distinct_lines(ax)
    for label, pts in series:
        xy = np.asarray(pts, dtype=float)
        ax.plot(xy[:, 0], xy[:, 1], marker="o" if len(xy) < 30 else None, markersize=3, label=label)
    ax.set_xlabel("epoch")
    ax.set_ylabel("training loss")
    if all(np.all(np.asarray(p, float)[:, 1] > 0) for _, p in series):
        ax.set_yscale("log")
    ax.set_title("Training loss")
    _legend(ax, len(series))
    ax.grid(alpha=0.3)
    return _png(fig, dpi)


def convergence_curves(series: list[tuple[str, dict]], dpi: int = 100, smooth: int = 15) -> bytes | None:
    """Error (degrees) against training steps, one panel per run: the training batches' median
    error (running median over ``smooth`` steps) and the held-out splits' MedErr points; a run
    with a warm-up phase (``phases``: first step, model) has a dotted line where each later
    phase starts and every phase's model written at the top."""
    series = [(label, c) for label, c in series if c and (c["train"] or c["held_out"])]
    if not series:
        return None
    plt = _pyplot()
    cols = min(3, len(series))
    rows = -(-len(series) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 2.9 * rows), squeeze=False, sharey=True,
                             layout="constrained")
    styles = {"val": ("tab:orange", "o"), "test": ("tab:red", "s"), "train": ("tab:green", "^")}
    for ax, (label, c) in zip(axes.flat, series):
        if c["train"]:
            xy = np.asarray(c["train"], dtype=float)
            k = max(1, min(smooth, len(xy)))
            med = np.array([np.median(xy[max(0, i - k + 1):i + 1, 1]) for i in range(len(xy))])
            ax.plot(xy[:, 0], med, color="tab:blue", lw=1.2, label="training batches")
        for split, points in sorted(c["held_out"].items()):
            xy = np.asarray(points, dtype=float)
            colour, marker = styles.get(split, ("tab:gray", "d"))
            ax.plot(xy[:, 0], xy[:, 1], color=colour, marker=marker, markersize=3, lw=1.0, label=f"{split} crops")
        phases = c.get("phases") or []
        if len(phases) > 1:
            for start, _ in phases[1:]:
                ax.axvline(start, color="0.45", ls=":", lw=1.0)
            for start, model in phases:
                ax.text(start, 0.97, f" {model}", transform=ax.get_xaxis_transform(), ha="left", va="top",
                        fontsize="x-small", color="0.3")
        ax.set_title(label, fontsize="medium")
        ax.set_xlabel("step")
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("error (deg)")
    for ax in list(axes.flat)[len(series):]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize="x-small")
    return _png(fig, dpi)


def image_grid(images: list[np.ndarray], titles: list[str], title: str, dpi: int = 100) -> bytes | None:
    """A grid of uint8 RGB images with small titles (the jitter preview)."""
    if not images:
        return None
    plt = _pyplot()
    cols = min(6, len(images))
    rows = int(np.ceil(len(images) / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(1.8 * cols, 1.95 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for ax, image, name in zip(axes.ravel(), images, titles):
        ax.imshow(image)
        ax.set_title(name, fontsize=7)
    fig.suptitle(title, fontsize=9)
    return _png(fig, dpi)


def azimuth_polar(series: list[tuple[str, np.ndarray, np.ndarray]], dpi: int = 100) -> bytes | None:
    """Polar plots of predicted against true azimuth (see the module docstring), one per model."""
    series = [(label, np.asarray(t, float), np.asarray(p, float)) for label, t, p in series if np.size(t)]
    if not series:
        return None
    plt = _pyplot()
    cols = min(3, len(series))
    rows = int(np.ceil(len(series) / cols))
    # constrained layout keeps each plot's theta labels (90 and 270 degrees) off its neighbours'
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 3.6 * rows), subplot_kw={"projection": "polar"},
                             squeeze=False, layout="constrained")
    for ax in axes.ravel()[len(series):]:
        ax.axis("off")
    circle = np.linspace(0, 2 * np.pi, 361)
    for ax, (label, true_az, pred_az) in zip(axes.ravel(), series):
        diff = np.mod(pred_az - true_az + 180.0, 360.0) - 180.0
        ok = np.isfinite(diff)
        ax.scatter(np.deg2rad(true_az[ok]), 180.0 + diff[ok], s=6, alpha=0.6)
        ax.plot(circle, np.full_like(circle, 180.0), color="gray", linewidth=1)
        ax.set_ylim(0, 360)
        ax.set_yticks([90, 180, 270], ["-90", "0", "+90"], fontsize=6)
        ax.set_theta_zero_location("N")
        ax.set_title(label, fontsize=8)
    fig.suptitle("Predicted vs true azimuth: angle = true azimuth, radius = 180 + error", fontsize=9)
    return _png(fig, dpi)
