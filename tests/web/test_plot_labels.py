"""Names of flagged sensors on the flattened helmet view are placed so that no two overlap (issue 16)."""

from __future__ import annotations

from itertools import combinations

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.text import Text

from service.reports import plots


def test_names_of_neighbouring_flagged_sensors_do_not_overlap():
    # 12 flagged sensors 8 mm apart on a 300 mm view: at 5.8 pt a name is ~20 mm wide, so side by side
    # at a fixed offset (the old placement) every neighbour's name overlaps the next
    rng = np.random.default_rng(0)
    x = np.concatenate([np.arange(12) * 8.0, rng.uniform(-150, 150, 200)])
    y = np.concatenate([np.zeros(12), rng.uniform(-150, 150, 200)])
    fig = Figure(figsize=(11.0, 4.0))
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 2, 1)
    ax.set_aspect("equal", adjustable="datalim")
    ax.scatter(x, y)
    plots._name_flagged(fig, ax, x, y, [(i, f"MEG{i + 1:04d}") for i in range(12)])
    canvas.draw()
    renderer = canvas.get_renderer()
    # the names' own boxes (an Annotation's extent would include its leader line)
    boxes = [Text.get_window_extent(t, renderer) for t in ax.texts]
    assert len(boxes) == 12
    overlapping = [(i, j) for (i, a), (j, b) in combinations(enumerate(boxes), 2) if a.overlaps(b)]
    assert not overlapping, overlapping
