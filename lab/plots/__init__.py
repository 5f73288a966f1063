"""Plots with matplotlib (the dev or plots extra; never the service): the bench's P-R curves and latency
histograms (lab/plots/bench.py) and the calibration residuals (lab/plots/calibration.py).

Every figure is a ``matplotlib.figure.Figure`` drawn on its own Agg canvas: no pyplot, no global backend, no
window, safe in any thread. Each series of a figure gets a ``Style`` of its own: a tab20 colour, a line style
and a marker, so that no two series look alike (17 bench methods among them).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from appliance.base.errors import GangueError

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

# The 15 filled markers first, then the line-drawn ones (drawn with a thicker edge: ``edge_width``).
MARKERS = ("o", "s", "^", "v", "D", "P", "X", "*", "<", ">", "h", "p", "d", "8", "H", "+", "x", "1", "2", "3", "4")
_LINE_MARKERS = frozenset(MARKERS[15:])
LINESTYLES = ("-", "--", "-.", ":")
# tab20 is 10 hues, each dark then light: the 10 dark ones first, then the light ones.
_TAB20_ORDER = (*range(0, 20, 2), *range(1, 20, 2))
DPI = 100


@dataclass(frozen=True)
class Style:
    colour: tuple[float, float, float]  # RGB in 0..1
    linestyle: str
    marker: str

    @property
    def edge_width(self) -> float:
        """Marker edge width: line-drawn markers need more to be seen beside filled ones."""
        return 1.8 if self.marker in _LINE_MARKERS else 1.0

    def line(self) -> dict[str, Any]:
        """The keyword arguments of ``Axes.plot`` that draw a line in this style."""
        return {
            "color": self.colour,
            "linestyle": self.linestyle,
            "marker": self.marker,
            "markeredgewidth": self.edge_width,
        }


def require_matplotlib(what: str) -> None:
    """Raise a one-line error naming ``what`` when matplotlib is not installed."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise GangueError(
            f"{what} needs matplotlib: install the plots extra (pip install -c constraints.txt "
            "'gangue-appliance[plots]'; the dev extra has it too)"
        ) from None


def styles(n: int) -> list[Style]:
    """``n`` styles, pairwise distinct: colour, line style and marker each distinct among the first 20
    (dark hues solid, then their light shades dashed), the whole triple distinct up to 420."""
    import matplotlib

    colours: Sequence[tuple[float, float, float]] = matplotlib.colormaps["tab20"].colors  # type: ignore[attr-defined]
    out = []
    for i in range(n):
        rgb = colours[_TAB20_ORDER[i % 20]]
        out.append(
            Style(
                (float(rgb[0]), float(rgb[1]), float(rgb[2])),
                LINESTYLES[(i // 10) % len(LINESTYLES)],
                MARKERS[i % len(MARKERS)],
            )
        )
    return out


def new_figure(width_in: float, height_in: float) -> Figure:
    """A figure on its own Agg canvas, laid out by matplotlib's constrained layout."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def ms_axis(ax: Axes, axis: str = "x") -> None:
    """A logarithmic milliseconds axis labelled 1, 2, 5, 10, 20, 50, ... (plain numbers, no minor labels)."""
    from matplotlib.ticker import FixedLocator, NullFormatter, StrMethodFormatter

    scale = ax.xaxis if axis == "x" else ax.yaxis
    (ax.set_xscale if axis == "x" else ax.set_yscale)("log")
    scale.set_major_locator(FixedLocator([m * 10.0**e for e in range(-1, 5) for m in (1, 2, 5)]))
    scale.set_major_formatter(StrMethodFormatter("{x:g}"))
    scale.set_minor_formatter(NullFormatter())


def save_png(fig: Figure, path: Path) -> Path:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, format="png", dpi=DPI, metadata={"Software": None})
    except OSError as exc:
        raise GangueError(f"{path}: cannot write PNG: {exc.strerror or exc}") from None
    return path
