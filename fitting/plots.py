"""The fit's ``loss.png``: loss curves per term over the iterations, stages marked, and the
per-class IoU at the end of each stage; drawn with matplotlib's Agg canvas (no display).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from fitting.fit import DATA_TERMS, STAGES

SIZE_PX = (900, 500)  # DATA_TERMS are drawn solid; the priors and penalties dashed
DPI = 100
NOT_TERMS = ("stage", "iteration")
OTHER_COLOUR = (0.45, 0.45, 0.45)  # an IoU class without a colour of its own (``person``)


def loss_terms(history: list[dict]) -> list[str]:
    """The loss terms of ``history`` in order of first appearance, ``total`` first."""
    keys = []
    for rec in history:
        keys += [k for k in rec if k not in NOT_TERMS and k not in keys]
    return sorted(keys, key=lambda k: k != "total")


def stage_spans(history: list[dict]) -> list[tuple[str, int, int]]:
    """``(stage name, first index, last index + 1)`` for each run of one stage in ``history``."""
    spans = []
    for i, rec in enumerate(history):
        s = int(rec.get("stage", 0))
        name = STAGES[s] if 0 <= s < len(STAGES) else str(s)
        if spans and spans[-1][0] == name:
            spans[-1] = (name, spans[-1][1], i + 1)
        else:
            spans.append((name, i, i + 1))
    return spans


def loss_figure(history: list[dict], iou_per_stage: dict | None = None, class_colours: dict | None = None):
    """The figure of ``loss.png`` (a :class:`matplotlib.figure.Figure` on an Agg canvas): left, each
    loss term per iteration on a log scale (values <= 0 left out; data terms solid, priors and
    penalties dashed), stage boundaries as vertical lines named at the top; right, when
    ``iou_per_stage`` ({stage: {class: IoU}}) has entries, each class's IoU at the end of each
    stage. ``class_colours``: class -> RGB in 0..255."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(SIZE_PX[0] / DPI, SIZE_PX[1] / DPI), dpi=DPI)
    FigureCanvasAgg(fig)
    has_iou = bool(iou_per_stage) and any(iou_per_stage.values())
    grid = fig.add_gridspec(1, 2, width_ratios=(2.4, 1)) if has_iou else fig.add_gridspec(1, 1)
    ax = fig.add_subplot(grid[0, 0])
    _loss_axes(ax, history)
    if has_iou:
        _iou_axes(fig.add_subplot(grid[0, 1]), iou_per_stage, class_colours or {})
    fig.tight_layout()
    return fig


def _loss_axes(ax, history: list[dict]) -> None:
    from matplotlib.ticker import MaxNLocator

    ax.set_title("loss per term", pad=16)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.grid(True, which="major", alpha=0.3)
    if not history:
        ax.text(0.5, 0.5, "no iterations", ha="center", va="center", transform=ax.transAxes)
        return
    x = np.arange(len(history))
    plotted = False
    for k in loss_terms(history):
        y = np.array([float(rec.get(k, np.nan)) for rec in history])
        y[~(y > 0)] = np.nan  # a log scale has no room for 0 (an unused term) or a missing value
        if np.isnan(y).all():
            continue
        style = {"color": "black", "lw": 2.0, "zorder": 3} if k == "total" else \
            {"lw": 1.2, "ls": "-" if k in DATA_TERMS else "--"}
        ax.plot(x, y, label=k, marker="." if len(x) < 20 else None, **style)
        plotted = True
    if plotted:
        ax.set_yscale("log")
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    ax.set_xlim(-0.5, len(history) - 0.5)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    for name, start, stop in stage_spans(history):
        if start > 0:
            ax.axvline(start - 0.5, color="grey", ls="--", lw=1)
        ax.text((start + stop - 1) / 2, 1.01, name, transform=ax.get_xaxis_transform(), ha="center", va="bottom",
                fontsize=9, color="dimgrey")


def _iou_axes(ax, iou_per_stage: dict, class_colours: dict) -> None:
    stages = [s for s in STAGES if s in iou_per_stage] + [s for s in iou_per_stage if s not in STAGES]
    classes = []
    for s in stages:
        classes += [c for c in iou_per_stage[s] if c not in classes]
    width = 0.8 / max(len(classes), 1)
    for j, c in enumerate(classes):
        colour = tuple(v / 255 for v in class_colours[c]) if c in class_colours else OTHER_COLOUR
        vals = [iou_per_stage[s].get(c, np.nan) for s in stages]
        ax.bar(np.arange(len(stages)) + (j - (len(classes) - 1) / 2) * width, vals, width, label=c, color=colour)
    ax.set_xticks(np.arange(len(stages)), stages)
    ax.set_ylim(0, 1)
    ax.set_ylabel("IoU")
    ax.set_title("IoU per stage", pad=16)
    ax.set_xlabel("at the end of the stage")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")


def write_loss_png(path: str | Path, history: list[dict], iou_per_stage: dict | None = None,
                   class_colours: dict | None = None) -> None:
    """:func:`loss_figure` as a PNG of :data:`SIZE_PX` pixels (not atomic: the caller's folder is)."""
    loss_figure(history, iou_per_stage, class_colours).savefig(str(path), dpi=DPI, format="png")
