"""The report's figures, drawn with matplotlib's object API (no pyplot state) on the Agg backend.

Each figure shows one or more quantities, a row each, on two helmet views:
the flattened helmet (an azimuthal equidistant map from above, where every
sensor is visible) and the side view from the left (y-z). Every row has its
colour bar with the quantity's unit. Flagged sensors are ringed in red and
named; calibrator coils are drawn on the displacement figure, flagged ones
in red.
"""

from __future__ import annotations

import io
import textwrap
from collections.abc import Callable
from dataclasses import dataclass

import matplotlib

matplotlib.use("Agg")
matplotlib.rcParams["svg.fonttype"] = "none"  # text stays text: smaller, searchable SVGs
matplotlib.rcParams["svg.hashsalt"] = "megcal"  # the same version renders to the same bytes
matplotlib.rcParams["pdf.compression"] = 6

import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.backends.backend_pdf import PdfPages  # noqa: E402
from matplotlib.colors import Normalize, TwoSlopeNorm  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from .compare import Comparison, flattened  # noqa: E402

FLAG_COLOUR = "#c4001a"
COIL_COLOUR = "#555555"
ROW_INCHES = 4.2
ROW_HEADING_INCHES = 0.38  # from the top of a row's axes to its heading, above the panel titles
MAX_NAMED_FLAGS = 12  # beyond this the names would cover the helmet; the table lists them all


@dataclass(frozen=True)
class Quantity:
    """One row of a figure: per-channel values, their label and unit, and how to colour them."""

    title: str
    unit: str
    values: np.ndarray | None  # None: not available (say why in ``missing``)
    missing: str = ""
    diverging: bool = False
    show_coils: bool = False


@dataclass(frozen=True)
class PlotSpec:
    name: str
    title: str
    quantities: Callable[[Comparison], list[Quantity]]


def _displacement(c: Comparison) -> list[Quantity]:
    previous = None if c.displacement_previous is None else 1e3 * c.displacement_previous
    return [
        Quantity("Displacement from nominal", "mm", 1e3 * c.displacement, show_coils=True),
        Quantity("Displacement from the previous active version", "mm", previous, "no previous active version"),
    ]


def _orientation(c: Comparison) -> list[Quantity]:
    previous = None if c.rotation_previous is None else np.rad2deg(c.rotation_previous)
    return [
        Quantity("Change of the normal from nominal", "deg", np.rad2deg(c.rotation)),
        Quantity("Change of the normal from the previous active version", "deg", previous, "no previous active version"),
    ]


def _gain(c: Comparison) -> list[Quantity]:
    return [Quantity("Gain relative to nominal", "%", 100 * c.gain_change, diverging=True)]


def _uncertainty(c: Comparison) -> list[Quantity]:
    def known(values: np.ndarray, scale: float) -> np.ndarray | None:
        return scale * values if np.isfinite(values).any() else None

    return [
        Quantity("Position uncertainty (RMS)", "\u00b5m", known(c.position_sd, 1e6), "the fit gave no covariance"),
        Quantity("Normal uncertainty (RMS angle)", "mrad", known(c.normal_sd, 1e3), "the fit gave no covariance"),
        Quantity("Gain uncertainty", "%", known(c.gain_sd, 100), "the fit gave no covariance"),
    ]


def _change(c: Comparison) -> list[Quantity]:
    missing = "no version to compare with"
    return [
        Quantity("Displacement from the compared version", "mm", None if c.displacement_previous is None else 1e3 * c.displacement_previous, missing),
        Quantity("Change of the normal from the compared version", "deg", None if c.rotation_previous is None else np.rad2deg(c.rotation_previous), missing),
    ]


def _z(c: Comparison) -> list[Quantity]:
    return [Quantity("Change over its sd (z, the larger of displacement and normal)", "sd", c.z_previous, "no version to compare with")]


# The compare page's figures: one version against any other (grey: excluded, flagged in either).
DIFF_PLOTS: dict[str, PlotSpec] = {
    spec.name: spec for spec in (PlotSpec("z", "Change over its sd", _z), PlotSpec("change", "Change between versions", _change))
}

PLOTS: dict[str, PlotSpec] = {
    spec.name: spec
    for spec in (
        PlotSpec("displacement", "Sensor displacement", _displacement),
        PlotSpec("orientation", "Sensor orientation change", _orientation),
        PlotSpec("gain", "Sensor gain", _gain),
        PlotSpec("uncertainty", "Calibration uncertainty per sensor", _uncertainty),
    )
}


def _norm(values: np.ndarray, diverging: bool) -> Normalize:
    finite = values[np.isfinite(values)]
    if diverging:
        half = max(float(np.max(np.abs(finite))), 1e-12)
        return TwoSlopeNorm(0.0, -half, half)
    low, high = float(np.min(finite)), float(np.max(finite))
    return Normalize(low, high if high > low else low + 1e-12)


def _helmet_axes(ax: Axes, xlabel: str, ylabel: str, title: str) -> None:
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize="medium")
    ax.grid(True, color="#dddddd", linewidth=0.5)
    ax.set_axisbelow(True)


def _row(fig: Figure, axes: tuple[Axes, Axes], cax: Axes, q: Quantity, c: Comparison, label: str) -> None:
    flat = 1e3 * flattened(c.positions, c.helmet_center, c.helmet_radius)
    side = 1e3 * (c.positions - c.helmet_center)
    views = (
        (axes[0], "flat", flat[:, 0], flat[:, 1], "x along the helmet (mm)", "y along the helmet (mm)", "flattened, from above"),
        (axes[1], "side", side[:, 1], side[:, 2], "y, front (mm)", "z, up (mm)", "side, from the left"),
    )
    # the side view draws the left hemisphere last, so the sensors nearest the viewer are on top
    order = np.argsort(-c.positions[:, 0])
    flagged = np.array([bool(f) for f in c.flags])
    for ax, key, x, y, xlabel, ylabel, view in views:
        gid = f"{label}-{key}"
        _helmet_axes(ax, xlabel, ylabel, view)
        if q.values is None:
            ax.scatter(x, y, s=14, color="#cccccc", gid=f"{gid}-sensors")
            ax.text(0.5, 0.5, q.missing, transform=ax.transAxes, ha="center", va="center", fontsize="large")
            continue
        known = np.isfinite(q.values)
        idx = order[known[order]]
        points = ax.scatter(
            x[idx], y[idx], c=q.values[idx], s=26, cmap="RdBu_r" if q.diverging else "viridis",
            norm=_norm(q.values, q.diverging), edgecolors="black", linewidths=0.3, gid=f"{gid}-sensors",
        )
        if (~known).any():
            ax.scatter(x[~known], y[~known], s=14, color="#cccccc", label="no value", gid=f"{gid}-unknown")
        if flagged.any():
            ax.scatter(
                x[flagged], y[flagged], s=110, facecolors="none", edgecolors=FLAG_COLOUR, linewidths=1.5,
                label=f"flagged sensor ({int(flagged.sum())})", gid=f"{gid}-flagged",
            )
            if ax is axes[0]:
                _name_flagged(fig, ax, x, y, [(int(i), c.names[i]) for i in np.flatnonzero(flagged)[:MAX_NAMED_FLAGS]])
        if q.show_coils and len(c.coil_positions):
            _coils(ax, c, flat_view=ax is axes[0], gid=gid)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="lower right", fontsize="x-small", framealpha=0.85)
    left = axes[0].get_position()
    fig.text(left.x0, left.y1 + ROW_HEADING_INCHES / fig.get_figheight(), f"{q.title} ({q.unit})", fontsize="large", weight="bold", va="bottom")
    if q.values is None:
        cax.set_axis_off()
        return
    bar = fig.colorbar(points, cax=cax)
    bar.set_label(f"{q.title} ({q.unit})")
    cax.set_gid(f"colorbar-{label}")


# Where a flagged sensor's name may go, in points from the sensor: close first, then
# further out on a leader line; each name takes the first place no other name holds.
LABEL_OFFSETS = [(dx * r, dy * r) for r in (6, 16, 28, 42, 58, 76) for dx, dy in
                 ((1, 1), (1, -1), (-1, 1), (-1, -1), (1, 0), (-1, 0), (0, 1), (0, -1))]
LABEL_POINTS = 5.8  # matplotlib's "x-small" at the default 10 pt


def _name_flagged(fig: Figure, ax: Axes, x: np.ndarray, y: np.ndarray, named: list[tuple[int, str]]) -> None:
    """Label flagged sensors by name so that no two names overlap, with leader lines when moved away."""
    ax.autoscale_view()
    (x0, x1), (y0, y1), box = ax.get_xlim(), ax.get_ylim(), ax.get_position()
    # points per data unit, from the axes' size on the page (aspect "equal" shrinks one side to the other)
    scale = 72 * min(box.width * fig.get_figwidth() / (x1 - x0), box.height * fig.get_figheight() / (y1 - y0))
    taken: list[tuple[float, float, float, float]] = []
    for i, name in named:
        w, h = 0.75 * LABEL_POINTS * len(name), 1.3 * LABEL_POINTS  # a little wider than DejaVu Sans's digits
        px, py = x[i] * scale, y[i] * scale
        for dx, dy in LABEL_OFFSETS:
            left = px + dx - (w if dx < 0 else 0 if dx > 0 else w / 2)
            bottom = py + dy - (h if dy < 0 else 0 if dy > 0 else h / 2)
            rect = (left, bottom, left + w, bottom + h)
            if not any(rect[0] < r[2] and r[0] < rect[2] and rect[1] < r[3] and r[1] < rect[3] for r in taken):
                break
        taken.append(rect)
        ax.annotate(name, (x[i], y[i]), xytext=(dx, dy), textcoords="offset points", fontsize=LABEL_POINTS,
                    color=FLAG_COLOUR, parse_math=False, ha="right" if dx < 0 else "left" if dx > 0 else "center",
                    va="top" if dy < 0 else "bottom" if dy > 0 else "center",
                    arrowprops=None if abs(dx) + abs(dy) <= 12 else {"arrowstyle": "-", "color": FLAG_COLOUR, "lw": 0.5})


def _coils(ax: Axes, c: Comparison, *, flat_view: bool, gid: str) -> None:
    if flat_view:
        xy = 1e3 * flattened(c.coil_positions, c.helmet_center, c.helmet_radius * 0.5)
    else:
        xy = 1e3 * (c.coil_positions - c.helmet_center)[:, 1:]
    bad = np.array([bool(f) for f in c.coil_flags])
    ax.scatter(xy[~bad, 0], xy[~bad, 1], marker="^", s=18, color=COIL_COLOUR, label="calibrator coil", gid=f"{gid}-coils")
    if bad.any():
        ax.scatter(xy[bad, 0], xy[bad, 1], marker="^", s=40, color=FLAG_COLOUR,
                   label=f"flagged coil ({int(bad.sum())})", gid=f"{gid}-coils-flagged")


def figure(name: str, comparison: Comparison, heading: str) -> Figure:
    """Build one of :data:`PLOTS` or :data:`DIFF_PLOTS` as a matplotlib figure (not attached to pyplot)."""
    spec = PLOTS.get(name) or DIFF_PLOTS[name]
    everything = spec.quantities(comparison)
    # A row with nothing to show (no previous version) collapses to one line under the title.
    quantities = [q for q in everything if q.values is not None] or everything[:1]
    missing = [f"{q.title}: {q.missing}." for q in everything if q not in quantities]
    # A fixed layout: matplotlib's constrained layout would cost more than the drawing itself.
    n = len(quantities)
    height = ROW_INCHES * n + 0.7 + 0.25 * len(missing)
    fig = Figure(figsize=(11.0, height))
    fig.suptitle(f"{spec.title}: {heading}", y=1 - 0.18 / height, fontsize="x-large", parse_math=False)
    for k, line in enumerate(missing):
        fig.text(0.07, 1 - (0.55 + 0.25 * k) / height, line, color="#555d66", va="top", gid=f"{name}-missing-{k}")
    grid = fig.add_gridspec(
        n, 3, width_ratios=(1, 1, 0.045), left=0.07, right=0.92, wspace=0.3, hspace=0.55,
        top=1 - (0.95 + 0.25 * len(missing)) / height, bottom=0.45 / height,
    )
    for r, q in enumerate(quantities):
        axes = (fig.add_subplot(grid[r, 0]), fig.add_subplot(grid[r, 1]))
        _row(fig, axes, fig.add_subplot(grid[r, 2]), q, comparison, f"{name}-{r}")
    return fig


def svg(name: str, comparison: Comparison, heading: str) -> bytes:
    buf = io.BytesIO()
    figure(name, comparison, heading).savefig(buf, format="svg", metadata={"Date": None})
    return buf.getvalue()


def pdf(comparison: Comparison, heading: str, summary_pages: list[Figure]) -> bytes:
    """The whole report as one PDF: the summary pages, then every figure."""
    buf = io.BytesIO()
    with PdfPages(buf, metadata={"Title": f"megcal calibration report - {heading}", "Creator": "megcal"}) as pages:
        for page in summary_pages:
            pages.savefig(page)
        for name in PLOTS:
            pages.savefig(figure(name, comparison, heading))
    return buf.getvalue()


# Text pages: A4, 7 pt table text. LINE is one line of it as a share of the
# page's height; CHARS about how many characters fit across a table, with room
# for each cell's padding (PAD_CHARS).
LINE, CHARS, PAD_CHARS = 0.0115, 118, 3
BOTTOM = 0.04  # the page's bottom margin, as a share of its height


def text_pages(title: str, blocks: list[tuple[str, list[list[str]], list[str]]]) -> list[Figure]:
    """A4 pages of tables: each block is (heading, rows, column labels).

    Columns get widths by their longest text, and text wider than its column
    wraps (rows grow), so that nothing runs off the page or over a neighbour;
    a block that would run past the bottom starts a new page.
    """
    pages: list[Figure] = []
    y = 0.0
    for heading, rows, columns in blocks:
        layout = _table_layout(rows, columns) if rows else None
        needed = 0.02 + (sum(layout[2]) if layout else 0.02)
        if not pages or y - needed < BOTTOM:
            fig = Figure(figsize=(8.27, 11.69))
            fig.text(0.06, 0.965, title if not pages else f"{title} (continued)", fontsize=14, weight="bold", va="top",
                     parse_math=False)  # names, ids, reasons and messages are user text: a "$" is not mathtext
            pages.append(fig)
            y = 0.93
        fig.text(0.06, y, heading, fontsize=11, weight="bold", va="top", parse_math=False)
        y -= 0.02
        if layout:
            y -= _table(fig, y, layout)
        else:
            fig.text(0.08, y, "none", fontsize=9, va="top")
            y -= 0.02
        y -= 0.035
    return pages


def _table_layout(rows: list[list[str]], columns: list[str]):
    """Wrapped cell texts, column widths (characters) and row heights (shares of the page) of one table."""
    texts = [columns, *rows] if columns else rows
    widths = _column_widths([max(len(str(r[j])) for r in texts) for j in range(len(texts[0]))], CHARS - PAD_CHARS * len(texts[0]))
    wrapped = [["\n".join(textwrap.wrap(str(cell), w, break_long_words=True) or [""]) for cell, w in zip(r, widths)]
               for r in texts]
    heights = [LINE * (0.6 + max(cell.count("\n") + 1 for cell in r)) for r in wrapped]
    return wrapped, [w + PAD_CHARS for w in widths], heights, bool(columns)


def _table(fig: Figure, top: float, layout) -> float:
    """Draw one laid-out table with its top at ``top``; returns its height (share of the page)."""
    wrapped, widths, heights, has_labels = layout
    height = sum(heights)
    ax = fig.add_axes((0.06, top - height, 0.88, height))
    ax.axis("off")
    table = ax.table(cellText=wrapped[1:] if has_labels else wrapped, colLabels=wrapped[0] if has_labels else None,
                     colWidths=[w / sum(widths) for w in widths], loc="upper left", cellLoc="left")
    table.auto_set_font_size(False)
    table.set_fontsize(7)
    for (r, _), cell in table.get_celld().items():
        cell.set_height(heights[r] / height)
        cell.get_text().set_verticalalignment("center")
        cell.get_text().set_parse_math(False)  # names, ids, reasons: user text, where "$" is not mathtext
    return height


def _column_widths(longest: list[int], total: int) -> list[int]:
    """Characters per column: each its longest text, the widest cut down one at a time until they fit."""
    widths = [max(3, n) for n in longest]
    while sum(widths) > total and max(widths) > 6:
        widths[widths.index(max(widths))] -= 1
    return widths
