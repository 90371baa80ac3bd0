"""The report of finished runs (`vogs-cp report RUN [RUN ...]`): a markdown table comparing them (one row per
run, from its summary.json), per-frame plots (from its frames.jsonl) of the message size, the Gaussians per
message, the packets' latency against the fusion deadline, IoU and mIoU (collaborative and single), and an
HTML page holding the table and the plots. Each plot is also written as PDF and 300 dpi PNG.

One run: each plot's line is the mean over the frame's messages (or egos), its band the least to the greatest
message. Several runs: one line per run.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from vogs_cp.agents.records import FRAMES_FILE, SUMMARY_FILE, FrameRow, RunSummary, read_rows, read_summary
from vogs_cp.errors import VogsCpError
from vogs_cp.protocol.names import REALTIME, VIRTUAL

REPORT_DIR = "report"  # the default output folder, inside the first run's
HTML_FILE = "report.html"
DEFAULT_DEADLINE_MS = 100.0  # RunConfig's; summaries written before it was a setting lack it
MAX_MARKED_FRAMES = 40  # more frames than this: lines without markers


class ReportError(VogsCpError):
    """A folder that is not a finished run, or an output folder that cannot be written."""


@dataclass(frozen=True)
class Run:
    """One run's folder, as the report names it, and its records."""

    path: Path
    name: str
    summary: RunSummary
    rows: tuple[FrameRow, ...]

    @property
    def deadline_ms(self) -> float:
        value = self.summary.config.get("deadline_ms") or self.summary.resolved.get("deadline_ms")
        return float(value) if value else DEFAULT_DEADLINE_MS

    @property
    def egos(self) -> list[str]:
        return list(self.summary.resolved.get("egos") or sorted({row.ego for row in self.rows}))


def load_run(path: str | Path, *, name: str | None = None) -> Run:
    """The run in ``path``; a folder that is not one is a ReportError naming it and what it lacks."""
    path = Path(path)
    if not path.exists():
        raise ReportError(f"{path}: no such folder")
    if not path.is_dir():
        raise ReportError(f"{path}: not a folder (expected a run's output folder, the --out of `vogs-cp run`)")
    for needed in (SUMMARY_FILE, FRAMES_FILE):
        if not (path / needed).is_file():
            raise ReportError(f"{path}: not a run folder: it has no {needed} (a finished `vogs-cp run --out` "
                              f"folder holds {SUMMARY_FILE} and {FRAMES_FILE})")
    return Run(path, name or path.name, read_summary(path), tuple(read_rows(path)))


def load_runs(paths: Sequence[str | Path]) -> list[Run]:
    """The runs, each named by its folder's name, or by the path given where two names are the same."""
    names = [Path(p).name or str(p) for p in paths]
    return [load_run(p, name=n if names.count(n) == 1 else str(p)) for p, n in zip(paths, names, strict=True)]


# --- the table ----------------------------------------------------------------------------------------------

TABLE_HEAD = ("run", "encoder", "fusion", "codec", "budget", "channel", "clock", "frames", "IoU", "mIoU",
              "IoU single", "mIoU single", "kB / message", "fused", "late", "lost")
_TEXT_COLUMNS = 8  # the columns before the figures (left-aligned)


def _score(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.2f}"


def _channel(config: dict) -> str:
    parts = [str(config.get("channel") or "ideal")]
    for key, text in (("rate_bps", lambda v: f"{v / 1e6:g} Mbit/s"), ("latency_ms", lambda v: f"{v:g} ms"),
                      ("jitter_ms", lambda v: f"jitter {v:g} ms"), ("loss", lambda v: f"loss {v:g}"),
                      ("range_m", lambda v: f"range {v:g} m")):
        if config.get(key) is not None:
            parts.append(text(config[key]))
    return ", ".join(parts)


def table_cells(run: Run) -> list[str]:
    """The run's row of the comparison table: its settings and its scores accumulated over the run."""
    s, config = run.summary, run.summary.config
    codec = str(config.get("codec") or "f32")
    if config.get("precision") not in (None, "full"):
        codec += f" ({config['precision']})"
    budget = config.get("budget")
    budget_text = "none" if budget is None else f"{budget / 1000:g} kB ({config.get('selection')})"
    clock = str(config.get("clock") or VIRTUAL)
    if clock == REALTIME and config.get("speed") not in (None, 1.0):
        clock += f" x{config['speed']:g}"
    encoder = s.encoder + ("" if s.vision_only else " (LiDAR)")
    packets = s.packets_by_status
    frames = f"{s.frames}" + ("" if s.complete else " (stopped early)")
    return [run.name, encoder, s.fusion, codec, budget_text, _channel(config), clock, frames,
            _score(s.iou), _score(s.miou), _score(s.iou_single), _score(s.miou_single),
            f"{s.mean_bytes_per_message / 1e3:.1f}",
            *(str(packets.get(k, 0)) for k in ("fused", "late", "lost"))]


def markdown_table(runs: Sequence[Run]) -> str:
    rows = [TABLE_HEAD, *(table_cells(r) for r in runs)]
    rule = "|" + "|".join(["---"] * _TEXT_COLUMNS + ["---:"] * (len(TABLE_HEAD) - _TEXT_COLUMNS)) + "|"
    lines = ["| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |" for cells in rows]
    return "\n".join([lines[0], rule, *lines[1:]])


def html_table(runs: Sequence[Run]) -> str:
    def row(cells: Sequence[str], tag: str) -> str:
        return "<tr>" + "".join(f'<{tag}{"" if i < _TEXT_COLUMNS else " class=num"}>{html.escape(c)}</{tag}>'
                                for i, c in enumerate(cells)) + "</tr>"

    body = "\n".join(row(table_cells(r), "td") for r in runs)
    return f"<table>\n<thead>{row(TABLE_HEAD, 'th')}</thead>\n<tbody>\n{body}\n</tbody>\n</table>"


# --- per-frame series ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PerFrame:
    """One quantity per frame: the mean over the frame's values, their least and greatest, how many."""

    frames: tuple[int, ...]
    mean: tuple[float, ...]
    low: tuple[float, ...]
    high: tuple[float, ...]
    count: tuple[int, ...]

    @classmethod
    def of(cls, values: dict[int, list[float]]) -> PerFrame:
        frames = tuple(sorted(f for f, v in values.items() if v))
        return cls(frames, tuple(sum(values[f]) / len(values[f]) for f in frames),
                   tuple(min(values[f]) for f in frames), tuple(max(values[f]) for f in frames),
                   tuple(len(values[f]) for f in frames))


def message_series(rows: Sequence[FrameRow], value_of: Callable) -> PerFrame:
    """``value_of(entry)`` over each frame's messages (packets of the frame decoded: fused or late)."""
    values: dict[int, list[float]] = {}
    for row in rows:
        for entry in row.rx:
            value = value_of(entry) if entry.is_message else None
            if value is not None:
                values.setdefault(row.frame, []).append(float(value))
    return PerFrame.of(values)


def score_series(rows: Sequence[FrameRow], field: str) -> PerFrame:
    """A score of each scored frame (the mean over the egos where several scored it)."""
    values: dict[int, list[float]] = {}
    for row in rows:
        value = getattr(row, field)
        if value is not None and math.isfinite(value):
            values.setdefault(row.frame, []).append(float(value))
    return PerFrame.of(values)


@dataclass(frozen=True)
class PlotSpec:
    name: str  # the files' stem
    title: str
    ylabel: str
    fields: tuple[str, ...]  # a FrameRow score (collaborative, then single), or one RxEntry field
    scale: float = 1.0  # a message value is divided by it (bytes -> kB)

    @property
    def of_messages(self) -> bool:
        return self.fields[0] in ("bytes", "n_gaussians", "latency_ms")


PLOTS = (
    PlotSpec("bytes_per_message", "Message size per frame", "message size (kB, on the wire)", ("bytes",), 1e3),
    PlotSpec("gaussians_per_message", "Gaussians per message", "Gaussians per message", ("n_gaussians",)),
    PlotSpec("latency", "Packet latency per frame", "latency (ms)", ("latency_ms",)),
    PlotSpec("iou", "IoU per frame", "IoU (%)", ("iou", "iou_single")),
    PlotSpec("miou", "mIoU per frame", "mIoU (%)", ("miou", "miou_single")),
)
SCORE_KINDS = ("collaborative", "single (ego alone)")


def series_of(run: Run, spec: PlotSpec) -> list[PerFrame]:
    if spec.of_messages:
        field, scale = spec.fields[0], spec.scale
        return [message_series(run.rows, lambda e: None if getattr(e, field) is None else getattr(e, field) / scale)]
    return [score_series(run.rows, f) for f in spec.fields]


# --- plots --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Plot:
    spec: PlotSpec
    png: Path
    pdf: Path
    caption: str


def _context(run: Run) -> str:
    """'encoder learned, fusion learned, scenario s, ego 493, 20 frames'"""
    s = run.summary
    egos = run.egos
    oracle = "" if s.vision_only else " (LiDAR, not vision-only)"
    who = f"ego {egos[0]}" if len(egos) == 1 else f"egos {', '.join(egos)} (mean)"
    return (f"encoder {s.encoder}{oracle}, fusion {s.fusion}, scenario {s.resolved.get('scenario')}, {who}, "
            f"{s.frames} frames")


def _clock_note(runs: Sequence[Run]) -> str:
    clocks = {str(r.summary.config.get("clock") or VIRTUAL) for r in runs}
    if clocks == {VIRTUAL}:
        return "simulated time (the channel model's)"
    if clocks == {REALTIME}:
        return "wall-clock time"
    return "simulated time under the virtual clock, wall-clock time under the real-time one"


def _caption(spec: PlotSpec, runs: Sequence[Run]) -> str:
    one = len(runs) == 1
    if spec.of_messages:
        what = {"bytes": "Size of each message on the wire (header and signature included)",
                "n_gaussians": "Gaussians in each message",
                "latency_ms": f"Latency of each message, in {_clock_note(runs)}, against the fusion deadline "
                              "(a message arriving after it is late and not fused)"}[spec.fields[0]]
        how = "line: mean over the frame's messages; band: least to greatest" if one else "mean over the " \
              "frame's messages, one line per run"
    else:
        what = f"{spec.ylabel.split(' ')[0]} of each frame against the collaborative ground truth, fused " \
               "(collaborative) and the ego's own Gaussians alone (single)"
        how = "" if one else "one colour per run"
    where = _context(runs[0]) if one else "; ".join(f"{r.name}: {_context(r)}" for r in runs)
    return f"{what}{f'; {how}' if how else ''}. {where}."


def _empty_note(ax, spec: PlotSpec) -> None:
    text = "no message was decoded in these runs" if spec.of_messages else "no frame was scored in these runs"
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="0.4")


def _single_dashes(index: int, runs: int) -> tuple[float, tuple[float, float]]:
    """The dash pattern of run ``index``'s single line: each run's dashes fall in the others' gaps, so single
    lines that coincide (the same ego and encoder in two runs) show every run's colour in turn."""
    slots = min(max(runs, 1), 4)
    return (3.0 * (index % slots), (3.0, 3.0 * (slots - 1) or 3.0))


def _same(a: PerFrame, b: PerFrame) -> bool:
    """``a`` repeats ``b`` in every frame it has."""
    other = dict(zip(b.frames, b.mean, strict=True))
    return bool(a.frames) and all(f in other and abs(other[f] - v) < 1e-9 for f, v in zip(a.frames, a.mean, strict=True))


def _draw_run(ax, run: Run, spec: PlotSpec, *, index: int, runs: int, marked: bool) -> tuple[list, list, list, list]:
    """The run's lines (and, alone, the band of its messages' spread); -> legend handles, their labels, the
    values drawn (for the y range) and notes (a single line equal to the collaborative one is drawn once)."""
    from matplotlib.patches import Patch

    from vogs_cp.agents.tools import figures

    one = runs == 1
    handles, labels, values, notes = [], [], [], []
    series = series_of(run, spec)
    for kind, line_series in enumerate(series):
        if not line_series.frames:
            continue
        if kind == 1 and _same(line_series, series[0]):
            notes.append(f"{'' if one else run.name + ': '}single = collaborative in every frame (nothing fused)")
            continue
        colour = f"C{kind}" if one else figures.style(index)["color"]
        marker = (figures.MARKERS[kind] if one else figures.style(index)["marker"]) if marked else None
        dashes = {} if kind == 0 else {"linestyle": "--"} if one else {"linestyle": _single_dashes(index, runs)}
        label = _series_label(run, spec, kind, one=one)
        line, = ax.plot(line_series.frames, line_series.mean, color=colour, marker=marker, markersize=4,
                        linewidth=1.4, zorder=2 + kind, **dashes)  # single over collaborative: both show
        values += line_series.mean
        if one and spec.of_messages and any(h > lo for lo, h in zip(line_series.low, line_series.high, strict=True)):
            ax.fill_between(line_series.frames, line_series.low, line_series.high, color=colour, alpha=0.18,
                            linewidth=0)
            values += line_series.low + line_series.high
            handles.append((Patch(facecolor=colour, alpha=0.18), line))
            labels.append(f"{label}; band: least to greatest")
        elif one or kind == 0:
            handles.append(line)
            labels.append(label)
    return handles, labels, values, notes


def plot_runs(runs: Sequence[Run], spec: PlotSpec, *, out: Path) -> Plot:
    """One plot of ``spec`` for ``runs`` (a band of the spread for a single run), saved as PNG and PDF."""
    from matplotlib.lines import Line2D
    from matplotlib.ticker import MaxNLocator

    from vogs_cp.agents.tools import figures

    fig, ax = figures.new_figure()
    one = len(runs) == 1
    marked = max(r.summary.frames for r in runs) <= MAX_MARKED_FRAMES
    handles, labels, values, notes = [], [], [], []
    for index, run in enumerate(runs):
        drawn = _draw_run(ax, run, spec, index=index, runs=len(runs), marked=marked)
        for into, part in zip((handles, labels, values, notes), drawn, strict=True):
            into += part
    deadlines = sorted({r.deadline_ms for r in runs}) if spec.fields == ("latency_ms",) else []
    for deadline in deadlines:
        handles.append(ax.axhline(deadline, color="0.2", linestyle=":", linewidth=1.2))
        labels.append(f"fusion deadline {deadline:g} ms")
    if not values:
        _empty_note(ax, spec)
    if not one and not spec.of_messages and values:  # the line styles, once for every run
        for kind, linestyle in zip(SCORE_KINDS, ("-", "--"), strict=True):
            handles.append(Line2D([], [], color="0.35", linestyle=linestyle))
            labels.append(kind)
    ax.set_ylim(*figures.fitted_range(values, include=deadlines))
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("frame", fontsize=figures.FONT_PT)
    ax.set_ylabel(spec.ylabel, fontsize=figures.FONT_PT)
    title = spec.title if not one else f"{spec.title}: run {runs[0].name}\n{_context(runs[0])}"
    ax.set_title(figures.wrap("\n".join([title, *notes])), fontsize=figures.FONT_PT)
    figures.legend_below(ax, handles=handles, labels=labels)
    png, pdf = figures.save(fig, out / f"{spec.name}.png")
    return Plot(spec, png, pdf, _caption(spec, runs))


def _series_label(run: Run, spec: PlotSpec, kind: int, *, one: bool) -> str:
    if one:
        return "mean per message" if spec.of_messages else SCORE_KINDS[kind]
    return f"{run.name} ({run.summary.frames} frames)"


# --- the page -----------------------------------------------------------------------------------------------

_STYLE = """body { font-family: sans-serif; max-width: 1000px; margin: 2em auto; color: #222; }
table { border-collapse: collapse; font-size: 0.9em; } th, td { padding: 0.25em 0.6em; border-bottom: 1px solid #ccc; }
td.num, th.num { text-align: right; } figure { margin: 2em 0; } img { width: 100%; max-width: 900px; }
figcaption { font-size: 0.9em; color: #444; }"""


def write_html(runs: Sequence[Run], plots: Sequence[Plot], path: Path) -> Path:
    """A page holding the table and every plot (the PNGs inside it, so it can be sent alone)."""
    title = f"vogs-cp report: {', '.join(r.name for r in runs)}"
    figures = []
    for plot in plots:
        data = base64.b64encode(plot.png.read_bytes()).decode()
        figures.append(f'<figure id="{plot.spec.name}"><img alt="{html.escape(plot.spec.title)}" '
                       f'src="data:image/png;base64,{data}">\n<figcaption>{html.escape(plot.caption)} '
                       f'<a href="{plot.pdf.name}">PDF</a>, <a href="{plot.png.name}">PNG</a></figcaption></figure>')
    folders = "".join(f"<li>{html.escape(r.name)}: <code>{html.escape(str(r.path.resolve()))}</code></li>" for r in runs)
    page = (f"<!doctype html>\n<html><head><meta charset=utf-8><title>{html.escape(title)}</title>"
            f"<style>{_STYLE}</style></head>\n<body>\n<h1>{html.escape(title)}</h1>\n<ul>{folders}</ul>\n"
            "<p>IoU and mIoU in percent, accumulated over each run against the collaborative ground truth; "
            "<em>single</em> is the ego's own Gaussians alone. kB / message: mean encoded packet on the wire.</p>\n"
            f"{html_table(runs)}\n{''.join(figures)}\n</body></html>\n")
    path.write_text(page)
    return path


def write_report(paths: Sequence[str | Path], *, out: str | Path | None = None) -> tuple[str, list[Path]]:
    """The report of the runs in ``paths`` into ``out`` (default ``<first run>/report``); -> the markdown
    table and the files written (the page first, then each plot's PNG and PDF)."""
    runs = load_runs(paths)
    out = Path(out) if out is not None else runs[0].path / REPORT_DIR
    if out.exists() and not out.is_dir():
        raise ReportError(f"{out}: --out is a file, not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportError(f"{out}: cannot make the report folder ({exc.strerror or exc})") from None
    plots = [plot_runs(runs, spec, out=out) for spec in PLOTS]
    page = write_html(runs, plots, out / HTML_FILE)
    return markdown_table(runs), [page, *(p for plot in plots for p in (plot.png, plot.pdf))]
