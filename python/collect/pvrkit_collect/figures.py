"""`python -m pvrkit_collect figures --spec SPEC.json --out DIR`: draws the PNG
figures of `pvrkit report` (src/report/figures.rs writes the spec).

Rust computes every number; this module only places them. Each figure has a
fixed pixel size (`width` x `height` at `dpi`, no tight bounding box), so the
PNGs are the same size on every machine, and PNG metadata carries no software
string or date, so the same spec draws the same bytes with the same matplotlib.
Each PNG is saved under a hidden temporary name beside its own and renamed into
place, so a figure under its name is always complete, whenever the drawing is
killed.

Spec: `{"figures": [figure, ...]}`, each figure
`{"file", "width", "height", "dpi", "title", "kind", ...}` with `kind`

- `bars`: `panels: [{title, ylabel, groups: [name], series: [{label, values: [y|null],
  annotations: [text|null]}]}]` - grouped bars side by side;
- `scatter`: `panels: [{title, xlabel, ylabel, points: [{label, group|null, x, y}],
  lines: [{label, group|null, intercept, slope, from, to}], annotation}]` - points coloured
  by group; a line with group null fits all points and is drawn solid grey, the others
  dashed in their group's colour;
- `trajectories`: `columns, colour_label, panels: [{title, x: [], y: [], colour: []}]` - a
  grid of 2-D paths, points coloured by a value in [0, 1].
"""

from __future__ import annotations

import io
import math
import os
from pathlib import Path

from .errors import UsageError
from .spec import read_spec
from .writing import write_then_rename

KINDS = ("bars", "scatter", "trajectories")


def add_parser(commands) -> None:
    parser = commands.add_parser("figures", help="draw pvrkit report's figures from a JSON spec")
    parser.add_argument("--spec", required=True, type=Path, help="the figure spec (JSON) that pvrkit report writes")
    parser.add_argument("--out", required=True, type=Path, help="directory for the PNG files")
    parser.set_defaults(run=run)


def run(args) -> int:
    spec = _load_spec(args.spec)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise UsageError(f"cannot create {args.out}: {error.strerror}") from None

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # Fixed text rendering, whatever the user's matplotlibrc says.
    plt.rcdefaults()
    plt.rcParams.update({"font.size": 9, "svg.hashsalt": "pvrkit", "axes.titlesize": 10})
    for figure in spec["figures"]:
        _draw(plt, figure, args.out / figure["file"])
    return 0


def _load_spec(path: Path) -> dict:
    spec = read_spec(path, "figure")
    figures = spec.get("figures") if isinstance(spec, dict) else None
    if not isinstance(figures, list):
        raise UsageError(f"{path}: expected an object with a 'figures' list")
    for index, figure in enumerate(figures):
        where = f"{path}: figure {index}"
        if not isinstance(figure, dict):
            raise UsageError(f"{where}: not an object")
        for key in ("file", "width", "height", "dpi", "title", "kind", "panels"):
            if key not in figure:
                raise UsageError(f"{where}: no '{key}'")
        if figure["kind"] not in KINDS:
            raise UsageError(f"{where}: kind {figure['kind']!r} is not one of {', '.join(KINDS)}")
        name = figure["file"]
        if not isinstance(name, str) or "/" in name or not name.endswith(".png"):
            raise UsageError(f"{where}: file {name!r} must be a plain *.png name")
        for key in ("width", "height", "dpi"):
            if not isinstance(figure[key], int) or figure[key] < 1:
                raise UsageError(f"{where}: {key} must be a positive integer")
        if not isinstance(figure["panels"], list) or not figure["panels"]:
            raise UsageError(f"{where}: 'panels' must be a non-empty list")
    return spec


def _draw(plt, figure: dict, path: Path) -> None:
    dpi = figure["dpi"]
    # A hair over the exact size: Agg truncates width*dpi to whole pixels.
    size = ((figure["width"] + 0.25) / dpi, (figure["height"] + 0.25) / dpi)
    fig = plt.figure(figsize=size, dpi=dpi)
    try:
        kind = figure["kind"]
        if kind == "bars":
            _bars(fig, figure["panels"])
        elif kind == "scatter":
            _scatter(fig, figure["panels"])
        else:
            _trajectories(fig, figure)
        # The trajectory panels' two-line titles reach into the top margin.
        fig.suptitle(figure["title"], y=0.995 if kind == "trajectories" else 0.98)
        _save(fig, path, dpi)
    except (KeyError, TypeError, ValueError) as error:
        raise UsageError(f"figure {figure['file']}: bad panel data ({error!r})") from None
    finally:
        plt.close(fig)
    _check_size(path, figure["width"], figure["height"])


def partial_path(path: Path) -> Path:
    """Where a figure is drawn before it takes its name (hidden, per process)."""
    return path.with_name(f".{path.name}.partial-{os.getpid()}")


def _save(fig, path: Path, dpi: int) -> None:
    partial = partial_path(path)
    png = io.BytesIO()
    fig.savefig(png, dpi=dpi, format="png", metadata={"Software": None})
    try:
        write_then_rename(path, partial, png.getvalue())
    except OSError as error:
        raise UsageError(f"cannot write {path}: {error.strerror or error}") from None
    finally:
        partial.unlink(missing_ok=True)


def _check_size(path: Path, width: int, height: int) -> None:
    with open(path, "rb") as file:
        header = file.read(24)
    found = (int.from_bytes(header[16:20], "big"), int.from_bytes(header[20:24], "big"))
    if found != (width, height):
        raise UsageError(f"{path}: drawn {found[0]}x{found[1]}, expected {width}x{height}")


def _bars(fig, panels: list) -> None:
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.24, top=0.86, wspace=0.15)
    for ax, panel in zip(axes, panels):
        groups = panel["groups"]
        series = panel["series"]
        width = 0.8 / max(len(series), 1)
        for index, one in enumerate(series):
            xs = [g + (index - (len(series) - 1) / 2) * width for g in range(len(groups))]
            heights = [math.nan if v is None else v for v in one["values"]]
            bars = ax.bar(xs, heights, width=width, label=one["label"], color=f"C{index}")
            for bar, note in zip(bars, one["annotations"]):
                if note is not None and math.isfinite(bar.get_height()):
                    ax.annotate(
                        note,
                        (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                        xytext=(0, 2),
                        textcoords="offset points",
                        ha="center",
                        va="bottom",
                        fontsize=6,
                        rotation=90,
                    )
        ax.set_xticks(range(len(groups)))
        ax.set_xticklabels(groups, rotation=30, ha="right")
        ax.set_ylim(0, 1.15)
        ax.set_ylabel(panel["ylabel"])
        ax.set_title(panel["title"])
        ax.legend(loc="upper right", fontsize=7, ncols=max(len(series), 1))


def _scatter(fig, panels: list) -> None:
    axes = fig.subplots(1, len(panels), squeeze=False)[0]
    fig.subplots_adjust(left=0.14 / len(panels), right=0.97, bottom=0.14, top=0.84, wspace=0.3)
    for ax, panel in zip(axes, panels):
        groups = sorted({p["group"] for p in panel["points"] if p.get("group") is not None})
        colour = {group: f"C{k}" for k, group in enumerate(groups)}
        xs = [p["x"] for p in panel["points"]]
        ys = [p["y"] for p in panel["points"]]
        lined = {line["group"] for line in panel.get("lines", [])}
        for group in [None, *groups]:
            mine = [p for p in panel["points"] if p.get("group") == group]
            # A group without its own line still says in the legend what its colour is.
            label = group if group is not None and group not in lined else None
            ax.scatter([p["x"] for p in mine], [p["y"] for p in mine], color=colour.get(group, "black"), label=label, zorder=3)
        for point in panel["points"]:
            ax.annotate(point["label"], (point["x"], point["y"]), xytext=(3, 3), textcoords="offset points", fontsize=7)
        for line in panel.get("lines", []):
            group = line["group"]
            low, high = line["from"], line["to"]
            ax.plot(
                [low, high],
                [line["intercept"] + line["slope"] * low, line["intercept"] + line["slope"] * high],
                color="0.6" if group is None else colour.get(group, "black"),
                linestyle="-" if group is None else "--",
                linewidth=1.5 if group is None else 1.2,
                label=line["label"],
                zorder=2,
            )
        if ax.get_legend_handles_labels()[1]:
            ax.legend(loc="best", fontsize=6)
        ax.set_xlabel(panel["xlabel"])
        ax.set_ylabel(panel["ylabel"])
        ax.set_title(panel["title"])
        ax.text(0.02, 0.02, panel["annotation"], transform=ax.transAxes, fontsize=6, va="bottom")
        ax.grid(True, alpha=0.3)
        ax.margins(x=0.2, y=0.15)  # room for the labels of the outermost points


def _trajectories(fig, figure: dict) -> None:
    panels = figure["panels"]
    columns = figure["columns"]
    if not isinstance(columns, int) or columns < 1:
        raise ValueError("columns must be a positive integer")
    rows = math.ceil(len(panels) / columns)
    axes = fig.subplots(rows, columns, squeeze=False)
    height = figure["height"]
    fig.subplots_adjust(left=0.03, right=0.86, bottom=30 / height, top=1 - 60 / height, wspace=0.15, hspace=0.3)
    scatter = None
    for index, ax in enumerate(axes.flat):
        if index >= len(panels):
            ax.axis("off")
            continue
        panel = panels[index]
        ax.plot(panel["x"], panel["y"], color="0.8", linewidth=0.8, zorder=1)
        scatter = ax.scatter(panel["x"], panel["y"], c=panel["colour"], cmap="viridis", vmin=0, vmax=1, s=12, zorder=2)
        ax.set_title(panel["title"], fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_xlabel("PC1", fontsize=7)
        ax.set_ylabel("PC2", fontsize=7)
    if scatter is not None:
        bar_axes = fig.add_axes([0.89, 0.1, 0.025, 0.7])
        fig.colorbar(scatter, cax=bar_axes, label=figure["colour_label"])
