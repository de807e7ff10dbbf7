"""Pictures of features and matches (matplotlib, the extra ``glfeat-client[viz]``).

* :func:`plot_keypoints`: one or more images side by side, keypoints coloured by score, with a colour bar;
* :func:`plot_matches`: two images side by side with a line per match, inliers and outliers in two colours when
  the matches were verified (``max_lines`` draws a random subset);
* :func:`plot_observations` and :func:`plot_sfm_images`: an SfM model's images with each keypoint coloured by whether
  it became a 3-D point, for the images that failed to register or have the fewest points;
* :func:`read_match_result`: the matches of a pair from hloc's ``features.h5`` + ``matches.h5``, as
  :func:`plot_matches` takes them.

Each plot function draws a new :class:`matplotlib.figure.Figure` on the Agg canvas (no pyplot, no global state),
saves it when given ``out`` (PNG, SVG, PDF or JPEG by the suffix) and returns it::

    f0, f1 = client.extract("a.jpg"), client.extract("b.jpg")
    viz.plot_keypoints("a.jpg", f0, out="a.png")
    viz.plot_matches("a.jpg", "b.jpg", client.match(f0, f1, geometry="fundamental"), out="ab.png", max_lines=500)

Images are drawn as displayed (after their EXIF orientation), as the service sees them, and side by side at the same
height. Coordinates are pixels of the original image with pixel centres at integers: pixel ``(0, 0)`` covers
``[-0.5, 0.5]²``, and an image shown at scale ``s`` puts ``x`` at ``(x + 0.5) * s - 0.5``. In a figure, the
collections of the match lines have the gid ``"inliers"``, ``"outliers"`` or ``"matches"`` (unverified), those of
the keypoints ``"keypoints"``, ``"triangulated"`` and ``"untriangulated"``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

from . import hloc, wire
from .images import ImageSource, _open, oriented_size

INSTALL_HINT = 'pictures need matplotlib: pip install "glfeat-client[viz]"'
#: Output formats, by file suffix.
SUFFIXES = (".png", ".svg", ".pdf", ".jpg", ".jpeg")
#: Output width in pixels when none is given.
DEFAULT_WIDTH = 1200
DPI = 100
INLIER_COLOR, OUTLIER_COLOR, MATCH_COLOR = "#3fdc5a", "#ff4040", "#3fb8ff"
TRIANGULATED_COLOR, UNTRIANGULATED_COLOR = "#3fb8ff", "#ff4040"
#: Gap between two images, as a fraction of their common height.
GAP = 0.02
#: How a title names the model that a verification fitted.
GEOMETRY_NAMES = {"fundamental": "the fundamental matrix", "homography": "the homography"}


def _matplotlib():
    """The matplotlib classes used here, imported on first use; ImportError naming the extra when missing."""
    try:
        from matplotlib import colormaps
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.cm import ScalarMappable
        from matplotlib.collections import LineCollection
        from matplotlib.colors import Normalize
        from matplotlib.figure import Figure
        from matplotlib.lines import Line2D
    except ImportError as err:
        raise ImportError(INSTALL_HINT) from err
    return {
        "colormaps": colormaps, "FigureCanvasAgg": FigureCanvasAgg, "ScalarMappable": ScalarMappable,
        "LineCollection": LineCollection, "Normalize": Normalize, "Figure": Figure, "Line2D": Line2D,
    }  # fmt: skip


# ---------------------------------------------------------------------------------------------------- images
def image_size(source: ImageSource) -> tuple[int, int]:
    """``(width, height)`` of an image as displayed (EXIF orientation applied); reads only a file's header."""
    if isinstance(source, np.ndarray):
        _check_array(source)
    return oriented_size(source)


def load_image(source: ImageSource, max_side: int | None = None) -> np.ndarray:
    """The pixels of an image as displayed: (H, W) uint8 for grey images, else (H, W, 3) uint8 RGB.

    Args:
        source: a path, encoded bytes, or a (H, W) / (H, W, 1|3|4) uint8 array (RGB, taken as displayed).
        max_side: if set, a larger image is reduced so that its long side is about this many pixels (for display:
            the caller keeps the full size for the coordinates).
    """
    if isinstance(source, np.ndarray):
        a = _check_array(source)
        im = Image.fromarray(a[:, :, :3] if a.ndim == 3 else a)
    else:
        with _open(source) as opened:
            if max_side and max(opened.size) > max_side:
                s = max_side / max(opened.size)  # JPEG: decode at a reduced scale, much faster for large photos
                opened.draft(opened.mode, (math.ceil(opened.size[0] * s), math.ceil(opened.size[1] * s)))
            try:
                im = ImageOps.exif_transpose(opened)
            except Exception:  # a broken EXIF block: shown as stored, as images.oriented_size reads it
                im = opened.copy()
        im = _eight_bit(im)
    if max_side and max(im.size) > max_side:
        im.thumbnail((max_side, max_side), Image.Resampling.BILINEAR)
    return np.asarray(im)


def _check_array(a: np.ndarray) -> np.ndarray:
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3, 4)):
        raise ValueError(f"an image array must be (H, W) or (H, W, 1|3|4) uint8, got {a.shape} {a.dtype}")
    return a[:, :, 0] if a.ndim == 3 and a.shape[2] == 1 else a


def _eight_bit(im: Image.Image) -> Image.Image:
    """``L`` for grey images (16-bit and float ones stretched to their range), ``RGB`` for the others."""
    if im.mode in ("L", "RGB"):
        return im
    if im.mode in ("1", "LA", "La") or (im.mode == "P" and _grey_palette(im)):
        return im.convert("L")
    if im.mode.startswith(("I", "F")):
        a = np.asarray(im, np.float64)
        lo, hi = (float(a.min()), float(a.max())) if a.size else (0.0, 1.0)
        return Image.fromarray(np.round((a - lo) * (255.0 / max(hi - lo, 1e-12))).astype(np.uint8))
    return im.convert("RGB")


def _grey_palette(im: Image.Image) -> bool:
    palette = np.asarray(im.getpalette() or [0, 0, 0]).reshape(-1, 3)
    return bool((palette == palette[:, :1]).all())


def _display_name(source: ImageSource) -> str | None:
    return Path(source).name if isinstance(source, str | os.PathLike) else None


# ---------------------------------------------------------------------------------------------------- layout
@dataclass(frozen=True)
class _Panel:
    """Where one image sits in the figure's drawing: its left edge (drawing units) and its display scale."""

    left: float
    scale: float
    size: tuple[int, int]  # (width, height) of the original image

    def place(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) pixels of the image -> (N, 2) drawing coordinates."""
        p = (np.asarray(points, np.float64).reshape(-1, 2) + 0.5) * self.scale - 0.5
        p[:, 0] += self.left
        return p

    @property
    def extent(self) -> tuple[float, float, float, float]:
        width, height = self.size
        return (self.left - 0.5, self.left + width * self.scale - 0.5, height * self.scale - 0.5, -0.5)

    @property
    def right(self) -> float:
        return self.left + self.size[0] * self.scale


@dataclass
class _Canvas:
    fig: object
    ax: object
    panels: list[_Panel]
    width: int
    band: int  # pixels of the title band at the top

    def text_size(self, fraction: float = 0.3) -> float:
        """A font size in points, as a fraction of the band's height."""
        return max(6.0, self.band * fraction * 72.0 / DPI)

    def marker_size(self) -> float:
        """Scatter marker area (points²): 4 output pixels across at 1200 pixels wide."""
        diameter_px = float(np.clip(self.width / 300.0, 3.0, 8.0))
        return (diameter_px * 72.0 / DPI) ** 2

    def line_width(self) -> float:
        return float(np.clip(self.width / 1500.0, 0.6, 2.0))


def _canvas(sizes: Sequence[tuple[int, int]], width: int | None) -> _Canvas:
    """A figure ``width`` pixels wide with a title band and the images side by side at their tallest one's height."""
    mpl = _matplotlib()
    width = DEFAULT_WIDTH if width is None else width
    if isinstance(width, bool) or not isinstance(width, int) or not 64 <= width <= 16384:
        raise ValueError(f"width must be an int number of pixels in [64, 16384], got {width!r}")
    for w, h in sizes:
        if w <= 0 or h <= 0:
            raise ValueError(f"cannot draw an empty {w}x{h} image")
    height = max(h for _, h in sizes)
    panels, left = [], 0.0
    for w, h in sizes:
        panels.append(_Panel(left, height / h, (int(w), int(h))))
        left = panels[-1].right + GAP * height
    drawing_width = panels[-1].right
    plot_px = max(1, round(width * height / drawing_width))
    band = round(float(np.clip(width * 0.045, 30, 90)))
    fig = mpl["Figure"](figsize=(width / DPI, (plot_px + band) / DPI), dpi=DPI)
    mpl["FigureCanvasAgg"](fig)
    ax = fig.add_axes((0.0, 0.0, 1.0, plot_px / (plot_px + band)))
    ax.set_axis_off()
    ax.set_xlim(-0.5, drawing_width - 0.5)
    ax.set_ylim(height - 0.5, -0.5)
    return _Canvas(fig, ax, panels, width, band)


def _draw_images(canvas: _Canvas, sources: Sequence[ImageSource]) -> None:
    for panel, source in zip(canvas.panels, sources, strict=True):
        shown = panel.size[0] * panel.scale * canvas.width / canvas.panels[-1].right  # output pixels across
        pixels = load_image(source, max_side=max(64, math.ceil(2 * shown * max(panel.size) / panel.size[0])))
        grey = pixels.ndim == 2
        canvas.ax.imshow(
            pixels, extent=panel.extent, cmap="gray" if grey else None, vmin=0 if grey else None,
            vmax=255 if grey else None, interpolation="antialiased", zorder=0,
        )  # fmt: skip
    canvas.ax.set_xlim(-0.5, canvas.panels[-1].right - 0.5)  # imshow widens the limits to its extent
    height = max(p.size[1] * p.scale for p in canvas.panels)
    canvas.ax.set_ylim(height - 0.5, -0.5)


def _label(canvas: _Canvas, index: int, text: str) -> None:
    """A line of text in the top-left corner of image ``index``."""
    panel = canvas.panels[index]
    pad = 0.012 * panel.size[1] * panel.scale
    canvas.ax.text(
        panel.left + pad, pad, text, color="white", fontsize=canvas.text_size(0.24), va="top", ha="left", zorder=5,
        bbox={"facecolor": "black", "alpha": 0.55, "edgecolor": "none", "boxstyle": "round,pad=0.25"},
    )  # fmt: skip


def _title(canvas: _Canvas, text: str) -> None:
    y = 1.0 - canvas.band / 2.0 / (canvas.fig.get_figheight() * DPI)
    canvas.fig.suptitle(text, x=0.008, y=y, fontsize=canvas.text_size(), va="center", ha="left")


def _band_box(canvas: _Canvas, x0: float, x1: float) -> tuple[float, float, float, float]:
    """A rectangle in the title band (figure fractions) from ``x0`` to ``x1`` across, a third of the band high."""
    fig_px = canvas.fig.get_figheight() * DPI
    h = canvas.band / 3.0 / fig_px
    return (x0, 1.0 - canvas.band * 0.28 / fig_px - h, x1 - x0, h)


def _legend(canvas: _Canvas, entries: Sequence[tuple[str, str]], points: bool = False) -> None:
    """Coloured handles (lines, or dots with ``points``) with labels, at the right of the title band."""
    mpl = _matplotlib()
    style = {"ls": "none", "marker": "o", "markersize": 7} if points else {"lw": 2.5 * canvas.line_width() + 1}
    handles = [mpl["Line2D"]([], [], color=c, label=t, **style) for c, t in entries]
    y = 1.0 - canvas.band / 2.0 / (canvas.fig.get_figheight() * DPI)
    canvas.fig.legend(
        handles=handles, loc="center right", bbox_to_anchor=(0.995, y), ncol=len(handles), frameon=False,
        fontsize=canvas.text_size(0.26), handlelength=1.5, columnspacing=1.2,
    )  # fmt: skip


def _check_size(what: str, expected, actual: tuple[int, int]) -> None:
    if expected is None:
        return
    expected = (int(expected[0]), int(expected[1]))
    if expected != (0, 0) and expected != tuple(actual):
        raise ValueError(
            f"{what} are of a {expected[0]}x{expected[1]} image, the image given is {actual[0]}x{actual[1]} "
            "(as displayed, after EXIF orientation): pass the image they were extracted from"
        )


def _finish(canvas: _Canvas, out: str | os.PathLike | None):
    if out is not None:
        save(canvas.fig, out)
    return canvas.fig


def check_output(out: str | os.PathLike, colors: int | None = None) -> Path:
    """``out`` as a Path when :func:`save` can write a picture there (before any work is done).

    Raises:
        ValueError: an unknown suffix, or ``colors`` out of range or for another format than PNG.
        ImportError: matplotlib is not installed.
    """
    _matplotlib()
    out = Path(out)
    if out.suffix.lower() not in SUFFIXES:
        raise ValueError(f"a picture's file name ends with one of {', '.join(SUFFIXES)}, got {out.name!r}")
    if colors is not None and (isinstance(colors, bool) or not isinstance(colors, int) or not 2 <= colors <= 256):
        raise ValueError(f"colors must be None or an int in [2, 256], got {colors!r}")
    if colors is not None and out.suffix.lower() != ".png":
        raise ValueError(f"colors applies to PNG files only, not {out.name!r}")
    return out


def save(fig, out: str | os.PathLike, colors: int | None = None) -> Path:
    """Write a figure of this module to ``out`` at its size in pixels; the suffix picks the format.

    Args:
        colors: a PNG with a palette of at most this many colours (2-256; a third of the bytes or less, for
            documents), instead of full colour.
    """
    out = check_output(out, colors)
    out.parent.mkdir(parents=True, exist_ok=True)
    if colors is None:
        fig.savefig(out, dpi=DPI, facecolor="white")
        return out
    fig.set_facecolor("white")
    fig.canvas.draw()
    rgb = Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[:, :, :3])
    rgb.quantize(colors, method=Image.Quantize.MEDIANCUT).save(out, format="PNG", optimize=True)
    return out


# --------------------------------------------------------------------------------------------------- keypoints
def _as_list(value) -> list:
    return list(value) if isinstance(value, list | tuple) else [value]


def plot_keypoints(
    images: ImageSource | Sequence[ImageSource],
    features: wire.ExtractResult | Sequence[wire.ExtractResult],
    *,
    names: Sequence[str | None] | None = None,
    out: str | os.PathLike | None = None,
    width: int | None = None,
    title: str | None = None,
    cmap: str = "turbo",
):
    """Images side by side with their keypoints coloured by score (a colour bar in the title band).

    Args:
        images: an image (path, encoded bytes or uint8 array) or a list of them.
        features: the features of each image (:class:`glfeat_client.Features`, e.g. from ``client.extract`` or
            :func:`glfeat_client.hloc.read_features`); their ``image_size`` must be the image's size as displayed.
        names: a label per image (default: the file names).
        out: write the picture there too (suffix: ``.png``, ``.svg``, ``.pdf``, ``.jpg``).
        width: of the picture in pixels (default 1200); the height follows from the images.
        title: the figure's title (default: the keypoint counts).
        cmap: a matplotlib colour map name.

    Returns:
        The :class:`matplotlib.figure.Figure`; its keypoint collections have the gid ``"keypoints"``.
    """
    mpl = _matplotlib()
    sources, feats = _as_list(images), _as_list(features)
    if len(sources) != len(feats) or not sources:
        raise ValueError(f"give one feature set per image: {len(sources)} images, {len(feats)} feature sets")
    names = list(names) if names is not None else [_display_name(s) for s in sources]
    sizes = [image_size(s) for s in sources]
    for f, size, name in zip(feats, sizes, names, strict=True):
        _check_size(f"the features of {name or 'the image'}", f.image_size, size)
    canvas = _canvas(sizes, width)
    _draw_images(canvas, sources)

    scores = [np.asarray(f.scores, np.float64).reshape(-1) for f in feats]
    every = np.concatenate(scores)
    lo, hi = (float(every.min()), float(every.max())) if every.size else (0.0, 1.0)
    norm = mpl["Normalize"](lo, hi if hi > lo else lo + 1e-6)
    colormap = mpl["colormaps"][cmap]
    for i, (f, s) in enumerate(zip(feats, scores, strict=True)):
        order = np.argsort(s, kind="stable")  # the best keypoints drawn last, on top
        xy = canvas.panels[i].place(np.asarray(f.keypoints)[order])
        canvas.ax.scatter(
            xy[:, 0], xy[:, 1], c=s[order], cmap=colormap, norm=norm, s=canvas.marker_size(), linewidths=0,
            zorder=2, gid="keypoints",
        )  # fmt: skip
        _label(canvas, i, " · ".join(t for t in (names[i], f"{len(s)} keypoints") if t))
    counts = [len(s) for s in scores]
    _title(canvas, title if title is not None else f"{' + '.join(map(str, counts))} keypoints, coloured by score")
    cax = canvas.fig.add_axes(_band_box(canvas, 0.78, 0.985))
    bar = canvas.fig.colorbar(mpl["ScalarMappable"](norm=norm, cmap=colormap), cax=cax, orientation="horizontal")
    bar.ax.tick_params(labelsize=canvas.text_size(0.2), length=2, pad=1)
    bar.ax.xaxis.set_ticks_position("bottom")
    canvas.fig.text(0.775, cax.get_position().y0 + cax.get_position().height / 2, "score", ha="right", va="center",
                    fontsize=canvas.text_size(0.24))  # fmt: skip
    return _finish(canvas, out)


# ----------------------------------------------------------------------------------------------------- matches
def read_match_result(
    features: str | os.PathLike, matches: str | os.PathLike, name0: str, name1: str
) -> wire.MatchResult:
    """The matches of ``(name0, name1)`` from hloc files, as a :class:`glfeat_contract.wire.MatchResult`
    (``inliers`` None: ``matches.h5`` holds no verification).

    Raises:
        KeyError: an image is not in ``features`` or the pair is not in ``matches`` (the message says which).
    """
    f0, f1 = (read_features(features, n) for n in (name0, name1))
    pairs, scores = hloc.read_matches(matches, name0, name1)
    return wire.MatchResult(
        keypoints0=f0.keypoints, keypoints1=f1.keypoints, matches=pairs, match_scores=scores,
        image_size0=f0.image_size, image_size1=f1.image_size,
    )  # fmt: skip


def read_features(path: str | os.PathLike, name: str) -> wire.ExtractResult:
    """:func:`glfeat_client.hloc.read_features`, whose KeyError for a missing image lists the names there are."""
    try:
        return hloc.read_features(path, name)
    except KeyError:
        names = hloc.list_names(path)
        some = ", ".join(repr(n) for n in names[:5]) + (", ..." if len(names) > 5 else "")
        raise KeyError(f"no image {name!r} in {path} ({len(names)} images: {some})") from None


def _match_segments(canvas: _Canvas, result: wire.MatchResult, pick: np.ndarray) -> np.ndarray:
    """(K, 2, 2) drawing coordinates of the chosen matches' end points."""
    m = np.asarray(result.matches, np.int64).reshape(-1, 2)[pick]
    a = canvas.panels[0].place(np.asarray(result.keypoints0).reshape(-1, 2)[m[:, 0]])
    b = canvas.panels[1].place(np.asarray(result.keypoints1).reshape(-1, 2)[m[:, 1]])
    return np.stack([a, b], axis=1)


def _check_matches(result: wire.MatchResult) -> tuple[np.ndarray, np.ndarray | None]:
    m = np.asarray(result.matches).reshape(-1, 2)
    n0, n1 = len(np.asarray(result.keypoints0).reshape(-1, 2)), len(np.asarray(result.keypoints1).reshape(-1, 2))
    if len(m) and (m.min() < 0 or m[:, 0].max() >= n0 or m[:, 1].max() >= n1):
        raise ValueError(f"match indices out of range of the keypoints ({n0} and {n1})")
    inliers = None if result.inliers is None else np.asarray(result.inliers, bool).reshape(-1)
    if inliers is not None and len(inliers) != len(m):
        raise ValueError(f"{len(inliers)} inlier flags for {len(m)} matches")
    return m, inliers


def plot_matches(
    image0: ImageSource,
    image1: ImageSource,
    result: wire.MatchResult,
    *,
    names: Sequence[str | None] | None = None,
    out: str | os.PathLike | None = None,
    width: int | None = None,
    max_lines: int | None = None,
    seed: int = 0,
    title: str | None = None,
):
    """Two images side by side and a line per match: inliers and outliers in two colours when ``result`` was
    verified (``inliers`` set), else all in one.

    Args:
        image0, image1: the images (path, encoded bytes or uint8 array).
        result: a :class:`glfeat_contract.wire.MatchResult` (``client.match``, or :func:`read_match_result`).
        names: a label per image (default: the file names).
        out: write the picture there too (suffix: ``.png``, ``.svg``, ``.pdf``, ``.jpg``).
        width: of the picture in pixels (default 1200).
        max_lines: draw at most this many matches, a random subset (``seed``) of inliers and outliers alike; the
            title still counts them all.
        title: the figure's title (default: the counts).

    Returns:
        The :class:`matplotlib.figure.Figure`; its line collections have the gid ``"inliers"`` and ``"outliers"``
        (verified) or ``"matches"``, one segment per match drawn.
    """
    mpl = _matplotlib()
    if max_lines is not None and (isinstance(max_lines, bool) or not isinstance(max_lines, int) or max_lines < 0):
        raise ValueError(f"max_lines must be None or an int >= 0, got {max_lines!r}")
    m, inliers = _check_matches(result)
    sources = [image0, image1]
    names = list(names) if names is not None else [_display_name(s) for s in sources]
    sizes = [image_size(s) for s in sources]
    for i, expected in enumerate((result.image_size0, result.image_size1)):
        _check_size(f"the matches' keypoints{i}", expected, sizes[i])
    canvas = _canvas(sizes, width)
    _draw_images(canvas, sources)

    total = len(m)
    pick = np.arange(total)
    if max_lines is not None and total > max_lines:
        pick = np.sort(np.random.default_rng(seed).choice(total, max_lines, replace=False))
    if inliers is None:
        groups = [("matches", MATCH_COLOR, pick, f"matches ({total})")]
    else:
        n_in = int(inliers.sum())
        groups = [
            ("outliers", OUTLIER_COLOR, pick[~inliers[pick]], f"outliers ({total - n_in})"),
            ("inliers", INLIER_COLOR, pick[inliers[pick]], f"inliers ({n_in})"),
        ]
    lw = canvas.line_width()
    for zorder, (gid, color, chosen, _) in enumerate(groups, start=2):
        segments = _match_segments(canvas, result, chosen)
        canvas.ax.add_collection(
            mpl["LineCollection"](segments, colors=color, linewidths=lw, alpha=0.75, zorder=zorder, gid=gid)
        )
        ends = segments.reshape(-1, 2)
        canvas.ax.scatter(ends[:, 0], ends[:, 1], color=color, s=canvas.marker_size(), linewidths=0, zorder=zorder)
    for i, kp in enumerate((result.keypoints0, result.keypoints1)):
        _label(canvas, i, " · ".join(t for t in (names[i], f"{len(np.asarray(kp).reshape(-1, 2))} keypoints") if t))
    if title is None:
        title = f"{total} matches"
        if inliers is not None:
            share = f" ({100.0 * inliers.sum() / total:.1f}%)" if total else ""
            fitted = GEOMETRY_NAMES.get(result.geometry or "", result.geometry)
            title += f", {int(inliers.sum())} inliers{share}" + (f" of {fitted}" if fitted else "")
        if len(pick) < total:
            title += f"; {len(pick)} drawn"
    _title(canvas, title)
    _legend(canvas, [(color, text) for _, color, _, text in reversed(groups)])
    return _finish(canvas, out)


# --------------------------------------------------------------------------------------------------------- SfM
def plot_observations(
    image: ImageSource,
    keypoints: np.ndarray,
    triangulated: np.ndarray,
    *,
    name: str | None = None,
    registered: bool = True,
    out: str | os.PathLike | None = None,
    width: int | None = None,
):
    """One image of an SfM model with its keypoints coloured by whether they became 3-D points.

    Args:
        image: the image (path, encoded bytes or uint8 array).
        keypoints: (N, 2) pixels of the image (pixel centres at integers: COLMAP's minus 0.5).
        triangulated: (N,) bool, whether each keypoint observes a 3-D point.
        registered: whether the image has a pose in the model (the title says when not).

    Returns:
        The :class:`matplotlib.figure.Figure`; gids ``"triangulated"`` and ``"untriangulated"``.
    """
    kp = np.asarray(keypoints, np.float64).reshape(-1, 2)
    mask = np.asarray(triangulated, bool).reshape(-1)
    if len(mask) != len(kp):
        raise ValueError(f"{len(mask)} flags for {len(kp)} keypoints")
    name = name if name is not None else _display_name(image)
    canvas = _canvas([image_size(image)], width)
    _draw_images(canvas, [image])
    n = int(mask.sum())
    groups = [("untriangulated", UNTRIANGULATED_COLOR, ~mask, f"no 3-D point ({len(kp) - n})"),
              ("triangulated", TRIANGULATED_COLOR, mask, f"3-D point ({n})")]  # fmt: skip
    for zorder, (gid, color, chosen, _) in enumerate(groups, start=2):
        xy = canvas.panels[0].place(kp[chosen])
        canvas.ax.scatter(xy[:, 0], xy[:, 1], color=color, s=canvas.marker_size(), linewidths=0, zorder=zorder,
                          gid=gid)  # fmt: skip
    if name:
        _label(canvas, 0, name)
    state = f"{n} of {len(kp)} keypoints are 3-D points" if registered else f"not registered; {len(kp)} keypoints"
    _title(canvas, state)
    _legend(canvas, [(color, text) for _, color, _, text in reversed(groups)], points=True)
    return _finish(canvas, out)


def sfm_observations(reconstruction, names: Iterable[str], features: str | os.PathLike | None = None):
    """Per image name: ``(keypoints (N, 2), triangulated (N,) bool, registered)``.

    A registered image's keypoints are those of the model (COLMAP's +0.5 taken off); an image without a pose
    (absent from the model, or ``reconstruction`` None) gets its keypoints from ``features`` (an hloc
    ``features.h5``; without it, none) and no 3-D point.
    """
    posed = {}
    if reconstruction is not None:
        posed = {img.name: img for img in reconstruction.images.values() if img.has_pose}
    out = {}
    for name in names:
        image = posed.get(name)
        if image is not None:
            points = list(image.points2D)
            kp = np.array([p.xy for p in points], np.float64).reshape(-1, 2) - 0.5
            out[name] = (kp, np.array([p.has_point3D() for p in points], bool), True)
        else:
            kp = read_features(features, name).keypoints if features is not None else np.zeros((0, 2))
            out[name] = (np.asarray(kp, np.float64).reshape(-1, 2), np.zeros(len(kp), bool), False)
    return out


def plot_sfm_images(
    reconstruction,
    image_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    names: Sequence[str],
    *,
    features: str | os.PathLike | None = None,
    count: int = 6,
    width: int | None = None,
) -> list[Path]:
    """Pictures of the weakest images of an SfM model (hloc's ``visualize_sfm_2d`` idea): those that failed to
    register, then the registered ones with the fewest 3-D points, ``count`` in all, one PNG each in ``out_dir``
    (the name with ``/`` replaced by ``-``, plus ``.png``); keypoints coloured by whether they became 3-D points.

    Args:
        reconstruction: a ``pycolmap.Reconstruction`` (e.g. ``SfMResult.reconstruction``), or None.
        image_dir: the folder the names are relative to.
        names: the images asked for (``SfMResult.images``).
        features: the run's ``features.h5``, for the keypoints of the images without a pose.

    Returns:
        The files written, weakest first.
    """
    observations = sfm_observations(reconstruction, names, features)
    weakest = sorted(observations, key=lambda n: (observations[n][2], int(observations[n][1].sum()), n))
    written = []
    for name in weakest[: max(0, count)]:
        kp, mask, registered = observations[name]
        out = Path(out_dir) / (name.replace("/", "-") + ".png")
        fig = plot_observations(Path(image_dir) / name, kp, mask, name=name, registered=registered, width=width)
        written.append(save(fig, out))
    return written
