"""A device's sensors across its cooldowns: each step's change, and the sensors that drift.

Room of the house: the reports room's trend view, pure functions of a
device's versions in order. Every step is the calibrations room's diff of a
version against the one before it (``diff_documents``), so the heatmap, the
timeline and the API agree on each number.

A jump is one step that stands out; a drift is a run of steps that each
stand out of the noise a little and all go the same way. A sensor drifts
over versions ``a .. b`` (at least two steps) when every step of the run has
``z >= STEP_Z``, each step's shift points within ``ALIGNED_COS`` of the one
before, and the whole run's displacement, set against the sds of its two
end versions, exceeds the diff's threshold. Under noise alone a step reaches
``z >= 2.5`` with probability 3e-4 (``z**2`` is chi-squared with 3 degrees
of freedom over 3), so two aligned such steps in a row are rare even over
50 cooldowns of 306 sensors; a 0.1 mm step at 30 um of sd (z ~ 3.3) passes.
"""

from __future__ import annotations

from dataclasses import dataclass
from html import escape

import numpy as np

from megcal_core.contract import GeometryDocument

from ..calibrations.diff import Diff, Floors, diff_documents

STEP_Z = 2.5
ALIGNED_COS = 0.5
Z_CAP = 10.0  # the heatmap's colour scale ends here; larger z are drawn as 10


@dataclass(frozen=True)
class Drift:
    """One sensor's drift: from version ``start`` to ``end``, its total displacement (m) and that over its sd."""

    name: str
    start: int
    end: int
    steps: int
    displacement: float
    z: float


@dataclass(frozen=True)
class Trend:
    """Sensors by steps: each step is version ``versions[k + 1]`` against ``versions[k]``.

    ``z`` (n_sensors, n_steps) is the displacement's z, nan where the sensor
    was excluded (flagged or absent in either version); ``moved`` marks the
    diff's moves. ``names`` are the newest version's channels.
    """

    versions: tuple[int, ...]
    names: tuple[str, ...]
    z: np.ndarray
    displacement: np.ndarray
    moved: np.ndarray
    drifts: tuple[Drift, ...]
    z_threshold: float


def trend(versions: list[tuple[int, GeometryDocument]], *, z_threshold: float, floors: Floors) -> Trend:
    """The trend of a device's versions, oldest first, as (version number, document) pairs."""
    numbers = tuple(v for v, _ in versions)
    names = tuple(c.name for c in versions[-1][1].channels) if versions else ()
    row = {n: i for i, n in enumerate(names)}
    steps = len(versions) - 1
    z = np.full((len(names), max(steps, 0)), np.nan)
    displacement = np.full_like(z, np.nan)
    shift = np.full((*z.shape, 3), np.nan)
    moved = np.zeros(z.shape, bool)
    for k in range(steps):
        d: Diff = diff_documents(versions[k + 1][1], versions[k][1], z_threshold=z_threshold, floors=floors)
        for c in d.channels:
            i = row.get(c.name)
            if i is not None and c.displacement_z is not None:
                z[i, k], displacement[i, k], shift[i, k], moved[i, k] = c.displacement_z, c.displacement, c.shift, c.moved
    drifts = tuple(_drifts(names, numbers, z, shift, [doc for _, doc in versions], z_threshold))
    return Trend(numbers, names, z, displacement, moved, drifts, z_threshold)


def _drifts(names, numbers, z, shift, documents, z_threshold: float):
    """Every sensor's longest run of aligned, significant steps whose total stands out (see the module's docstring)."""
    significant = np.nan_to_num(z) >= STEP_Z
    unit = shift / np.where(np.isfinite(z) & (z > 0), np.linalg.norm(np.nan_to_num(shift), axis=2), np.inf)[..., None]
    aligned = np.zeros_like(significant)
    aligned[:, 1:] = np.nansum(unit[:, 1:] * unit[:, :-1], axis=2) >= ALIGNED_COS
    sds = [{c.name: c.position_sd for c in doc.channels} for doc in documents]
    positions = [{c.name: c.position for c in doc.channels} for doc in documents]
    for i in np.flatnonzero(significant.sum(axis=1) >= 2):
        best = None
        k = 0
        while k < z.shape[1]:
            if not significant[i, k]:
                k += 1
                continue
            end = k + 1
            while end < z.shape[1] and significant[i, end] and aligned[i, end]:
                end += 1
            if end - k >= 2:
                run = _run(names[i], numbers, k, end, sds, positions)
                if run is not None and run.z > z_threshold and (best is None or run.z > best.z):
                    best = run
            k = end
        if best is not None:
            yield best


def _run(name, numbers, k, end, sds, positions) -> Drift | None:
    """The drift of ``name`` over steps ``k .. end - 1``: from version index k to index end."""
    a, b = sds[k].get(name), sds[end].get(name)
    if a is None or b is None:
        return None
    d = float(np.linalg.norm(np.subtract(positions[end][name], positions[k][name])))
    return Drift(name, numbers[k], numbers[end], end - k, d, d / float(np.hypot(a, b)))


# The heatmap: a cell per sensor and step, sensors across (channel order), cooldowns down (oldest on top).
CELL_W, CELL_H, LEFT, TOP, BOTTOM = 3, 12, 46, 34, 40
_STOPS = ((0.0, (247, 251, 255)), (0.2, (198, 219, 239)), (0.5, (107, 174, 214)), (0.8, (33, 113, 181)), (1.0, (8, 48, 107)))


def _colour(z: np.ndarray) -> list[str]:
    """A sequential blue scale of z from 0 to Z_CAP; grey for nan (excluded)."""
    t = np.clip(np.nan_to_num(z, nan=-1.0) / Z_CAP, -1, 1)
    xs = [s for s, _ in _STOPS]
    rgb = np.stack([np.interp(t, xs, [c[j] for _, c in _STOPS]) for j in range(3)], axis=-1).astype(int)
    return ["#bbbbbb" if v < 0 else f"#{r:02x}{g:02x}{b:02x}" for v, (r, g, b) in zip(t, rgb)]


def svg(t: Trend, device_id: str) -> bytes:
    """The trend as an SVG heatmap: z of each step's displacement, moves outlined, drifting sensors named."""
    n, m = t.z.shape
    drift_rows = 14 * len(t.drifts)
    width = max(LEFT + CELL_W * n + 10, 520)
    height = TOP + CELL_H * max(m, 1) + BOTTOM + drift_rows
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {width} {height}" width="{width}" height="{height}" '
           f'font-family="DejaVu Sans, sans-serif" font-size="10" role="img" aria-labelledby="trend-title">',
           f'<title id="trend-title">{escape(device_id)}: z of each sensor\'s displacement from one cooldown to the next</title>',
           f'<text x="{LEFT}" y="13" font-size="11" font-weight="bold">Displacement z against the version before '
           f'(colour capped at {Z_CAP:g}; moves outlined in red)</text>',
           f'<text x="{LEFT}" y="27" font-size="9">{n} sensors across, in channel order; grey: flagged or absent in either version</text>']
    colours = _colour(t.z.T.ravel())
    cells = [f'<rect x="{LEFT + CELL_W * i}" y="{TOP + CELL_H * k}" width="{CELL_W}" height="{CELL_H}" fill="{colours[k * n + i]}"/>'
             for k in range(m) for i in range(n)]
    out.append(f'<g id="trend-cells" shape-rendering="crispEdges">{"".join(cells)}</g>')
    moved = [f'<rect x="{LEFT + CELL_W * i - 1}" y="{TOP + CELL_H * k}" width="{CELL_W + 2}" height="{CELL_H}"/>'
             for i, k in zip(*np.nonzero(t.moved))]
    out.append(f'<g id="trend-moved" fill="none" stroke="#c4001a" stroke-width="1.2">{"".join(moved)}</g>')
    out.extend(f'<text x="{LEFT - 4}" y="{TOP + CELL_H * k + CELL_H - 2}" text-anchor="end" font-size="8">v{t.versions[k + 1]}</text>'
               for k in range(m) if m <= 25 or k % 5 == 0)
    rows = {name: i for i, name in enumerate(t.names)}
    bottom = TOP + CELL_H * max(m, 1)
    marks = []
    for j, d in enumerate(t.drifts):
        x = LEFT + CELL_W * rows[d.name] + CELL_W / 2
        y = bottom + 16 + 14 * j
        marks.append(f'<line x1="{x}" y1="{TOP}" x2="{x}" y2="{y - 9}" stroke="#c4001a" stroke-dasharray="2 2"/>'
                     f'<text x="{min(x, width - 160)}" y="{y}" fill="#c4001a">{escape(d.name)} drifts v{d.start}\u2013v{d.end}</text>')
    out.append(f'<g id="trend-drifts">{"".join(marks)}</g>')
    out.append("</svg>")
    return "".join(out).encode()
