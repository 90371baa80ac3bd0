"""The report of a sweep: `sweep.csv` (one row per point), `sweep.md` (the table, headed by the command)
and the plots (mIoU against MB per message, latency, pose noise) of the axes swept with several values, each
a 300 dpi PNG (the file named in PLOT_FILES) and a PDF of the same name, drawn as ``agents.tools.figures``
has every report's figures."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from vogs_cp.agents.records import PACKET_STATUSES
from vogs_cp.agents.tools.sweep import AXES_BY_NAME, PointOutcome, SweepPoint, point_slug

METRIC_COLUMNS = ("iou", "miou", "iou_single", "miou_single", "mb_per_message", "gaussians_per_message",
                  "packets_fused", "packets_late", "packets_lost", "packets_rejected", "packets_out_of_range",
                  "realtime_factor")
PLOT_FILES = {"mb": "miou_vs_mb.png", "latency": "miou_vs_latency.png", "pose_noise": "miou_vs_pose_noise.png"}


def _without(values, *axes: str) -> tuple:
    return tuple((n, v) for n, v in values if n not in axes)


def accumulate_scenarios(outcomes: Sequence[PointOutcome]) -> list[PointOutcome]:
    """One outcome per setting of the other axes, its scenarios' points merged exactly: the egos' metric
    states (IoU and mIoU accumulated over every frame of every scenario) and every row's packets. A setting
    with a failed scenario is failed."""
    from dataclasses import replace

    from vogs_cp.agents.records import Accumulated, RxTotals, Scores, read_ego_parts, read_rows
    from vogs_cp_core.metrics import OccupancyMetric

    groups: dict[tuple, list[PointOutcome]] = {}
    for outcome in outcomes:
        groups.setdefault(_without(outcome.point.values, "scenarios"), []).append(outcome)
    merged = []
    for values, members in groups.items():
        point = SweepPoint(values, point_slug(values), members[0].point.config)
        if any(m.summary is None for m in members):
            merged.append(PointOutcome(point, "failed", None, members[0].log_path))
            continue
        collab, single, rows = OccupancyMetric(), OccupancyMetric(), []
        for member in members:
            out = Path(member.point.config.out)
            for part in read_ego_parts(out):
                collab.merge(OccupancyMetric.from_state(part.metric_state["collab"]))
                single.merge(OccupancyMetric.from_state(part.metric_state["single"]))
            rows += read_rows(out)
        first = members[0].summary
        summary = replace(first, **Accumulated.fields_of(Scores.of(collab.compute()), Scores.of(single.compute()),
                                                         RxTotals.of_rows(rows)),
                          frames=sum(m.summary.frames for m in members), rows=len(rows), realtime_factor=None,
                          resolved={**first.resolved, "scenario": f"{len(members)} scenarios",
                                    "scenarios": [m.summary.resolved.get("scenario") for m in members]})
        merged.append(PointOutcome(point, "ran", summary, members[0].log_path))
    return merged


def against_unbudgeted(outcomes: Sequence[PointOutcome]) -> dict[str, tuple[float | None, float | None]]:
    """slug -> (its MB per message as a share of the same setting without a budget, the share of that setting's
    collaborative mIoU gain over single it keeps); None where there is no unbudgeted point to compare with."""
    # without a budget the selection is moot: the one unbudgeted point serves every policy
    free = {_without(o.point.values, "budgets", "selections"): o.summary for o in outcomes
            if dict(o.point.values).get("budgets", 0) is None and o.summary is not None}
    shares = {}
    for o in outcomes:
        base = free.get(_without(o.point.values, "budgets", "selections"))
        s = o.summary
        if base is None or s is None or not base.mean_bytes_per_message:
            shares[o.point.slug] = (None, None)
            continue
        gain, base_gain = _gain(s), _gain(base)
        kept = None if gain is None or not base_gain else gain / base_gain
        shares[o.point.slug] = (s.mean_bytes_per_message / base.mean_bytes_per_message, kept)
    return shares


def _gain(s) -> float | None:
    return None if s.miou is None or s.miou_single is None else s.miou - s.miou_single


def point_row(outcome: PointOutcome) -> dict[str, Any]:
    """One CSV row: the point's swept values, its status and its whole-run scores (empty when it failed)."""
    row: dict[str, Any] = {"point": outcome.point.slug}
    for name, value in outcome.point.values:
        row.update(AXES_BY_NAME[name].columns(value))
    spec = outcome.point.config.codec_spec.record()  # the whole codec, whether swept or not
    row["codec_spec"] = " ".join([spec["name"], spec["precision"], *(f"{k}={v}" for k, v in spec["options"].items())])
    s = outcome.summary
    row["status"] = "failed" if s is None else "ok"
    packets = {} if s is None else s.packets_by_status
    metrics = {
        "iou": None if s is None else s.iou,
        "miou": None if s is None else s.miou,
        "iou_single": None if s is None else s.iou_single,
        "miou_single": None if s is None else s.miou_single,
        "mb_per_message": None if s is None else s.mean_bytes_per_message / 1e6,
        "gaussians_per_message": None if s is None else s.mean_gaussians_per_message,
        **{f"packets_{status}": packets.get(status) for status in PACKET_STATUSES},
        "realtime_factor": None if s is None else s.realtime_factor,
    }
    row.update({k: "" if v is None else v for k, v in metrics.items()})
    return row


def write_csv(outcomes: Sequence[PointOutcome], path: str | Path) -> Path:
    import csv

    shares = against_unbudgeted(outcomes)
    rows = [{**point_row(o), **dict(zip(("volume_share", "gain_kept"), ("" if v is None else v for v in shares[o.point.slug])))}
            for o in outcomes]
    columns = list(rows[0]) if rows else ["point", "status", *METRIC_COLUMNS]
    path = Path(path)
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
    return path


def _cell(value: Any, digits: int) -> str:
    return "n/a" if value is None or value == "" else f"{value:.{digits}f}"


def markdown_table(outcomes: Sequence[PointOutcome]) -> str:
    """A markdown table of the points: swept values, MB and Gaussians per message, IoU and mIoU (percent)."""
    names = [name for name, _ in outcomes[0].point.values] if outcomes else []
    budgeted = "budgets" in names  # the shares against the unbudgeted point mean nothing on other axes
    head = [AXES_BY_NAME[n].label for n in names] + ["MB / message", "Gaussians / message", "IoU", "mIoU",
                                                      "IoU single", "mIoU single", "fused", "late", "lost",
                                                      "real-time factor"]
    head += ["volume vs no budget", "gain kept"] if budgeted else []
    shares = against_unbudgeted(outcomes)
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * len(names) + ["---:"] * (len(head) - len(names))) + "|"]
    for outcome in outcomes:
        cells = [_display(n, v) for n, v in outcome.point.values]
        s = outcome.summary
        if s is None:
            cells += ["failed"] + [""] * (len(head) - len(names) - 1)
        else:
            cells += [f"{s.mean_bytes_per_message / 1e6:.4f}", f"{s.mean_gaussians_per_message:.0f}",
                      _cell(s.iou, 2), _cell(s.miou, 2), _cell(s.iou_single, 2), _cell(s.miou_single, 2),
                      *(str(s.packets_by_status.get(k, 0)) for k in ("fused", "late", "lost")),
                      _cell(s.realtime_factor, 3)]
            cells += [_percent(v) for v in shares[outcome.point.slug]] if budgeted else []
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _percent(value: float | None) -> str:
    return "" if value is None else f"{100 * value:.1f} %"


def _display(name: str, value: Any) -> str:
    return AXES_BY_NAME[name].cell(value)


def _preamble(outcomes: Sequence[PointOutcome]) -> str:
    done = [o.summary for o in outcomes if o.summary is not None]
    failed = sum(o.summary is None for o in outcomes)
    if not done:
        return f"All {len(outcomes)} points failed."
    first = done[0]
    config, resolved = first.config, first.resolved
    where = "the embedded default scenario" if resolved.get("default_data") else f"`{resolved.get('data')}`"
    scenarios = sorted({str(s.resolved.get("scenario")) for s in done})
    which = f"scenario `{scenarios[0]}`" if len(scenarios) == 1 else \
        f"scenarios {', '.join(f'`{n}`' for n in scenarios)}"
    frames = sorted({s.frames for s in done})
    text = (f"{len(outcomes)} virtual-clock runs of {where} ({which}, "
            f"{'/'.join(map(str, frames))} frames each, encoder `{first.encoder}`, fusion `{first.fusion}`, "
            f"channel `{config.get('channel')}`). IoU and mIoU in percent, accumulated over the run against the "
            "collaborative ground truth; *single* is the ego's own Gaussians alone. MB / message: mean encoded "
            "packet size on the wire (header and signature included).")
    if first.encoder == "oracle":
        text += " The oracle encoder fits Gaussians to LiDAR: an upper bound, not vision-only."
    if failed:
        text += f" {failed} point(s) failed."
    return text


def write_markdown(outcomes: Sequence[PointOutcome], path: str | Path, *, command: str | None = None) -> Path:
    """The table of every point; with several scenarios, first the table accumulated over them."""
    path = Path(path)
    made_by = f"Made by `{command}`.\n\n" if command else ""
    text = f"{made_by}{_preamble(outcomes)}\n\n"
    if len({dict(o.point.values).get("scenarios") for o in outcomes}) > 1:
        text += ("Accumulated over the scenarios (every frame of every scenario; a setting with a failed scenario "
                 f"is failed):\n\n{markdown_table(accumulate_scenarios(outcomes))}\n\nEach scenario:\n\n")
    path.write_text(f"{text}{markdown_table(outcomes)}\n")
    return path


def _short(name: str, value: Any) -> str:
    """A swept value as a legend reads it: 'f16', '6400 Gaussians', '50 ms', '2 agents'."""
    return AXES_BY_NAME[name].legend(value)


def _series_label(values: Sequence[tuple[str, Any]], what: str) -> str:
    """'f16, lacks selection: collaborative'; just 'collaborative' for a plot of one series."""
    return ": ".join(part for part in (", ".join(_short(n, v) for n, v in values), what) if part)


# Communication volumes of the paper's Table (Semantic-OPV2V): marked on the MB plot as volumes only,
# since their mIoU was measured on other data.
PAPER_VOLUMES_MB = {"paper (25,600 Gaussians)": 1.07, "paper (6,400 Gaussians)": 0.27, "CoHFF": 0.78}


def _plot_title(title: str, outcomes: Sequence[PointOutcome]) -> str:
    """The plot's title and a line naming the encoder, fusion, scenario and frames of the runs."""
    done = [o.summary for o in outcomes if o.summary is not None]
    if not done:
        return title
    first = done[0]
    encoders = sorted({s.encoder for s in done})
    fusions = sorted({s.fusion for s in done})
    oracle = " (LiDAR, not vision-only)" if encoders == ["oracle"] else ""
    names = first.resolved.get("scenarios")  # several, accumulated (accumulate_scenarios)
    where = f"{len(names)} scenarios" if names else f"scenario {first.resolved.get('scenario')}"
    frames = "/".join(str(n) for n in sorted({s.frames for s in done}))
    return (f"{title}\nencoder {', '.join(encoders)}{oracle}, fusion {', '.join(fusions)}, "
            f"{where}, {frames} frames per point")


def _series(outcomes: Sequence[PointOutcome], *, x_of: Callable[[PointOutcome], float],
            grouped_by: Callable[[PointOutcome], tuple]) -> dict[tuple, list[PointOutcome]]:
    """The points with a score, by series, each sorted along x."""
    groups: dict[tuple, list[PointOutcome]] = {}
    for outcome in outcomes:
        if outcome.summary is not None and outcome.summary.miou is not None:
            groups.setdefault(grouped_by(outcome), []).append(outcome)
    return {key: sorted(members, key=x_of) for key, members in groups.items()}


def _draw_marks(ax, renderer, marks: Mapping[str, float]) -> list[tuple]:
    """Each mark a vertical dotted line, its label beside it where it covers least; -> the boxes of every
    line, marker and mark label (where the points' labels must not go)."""
    from vogs_cp.agents.tools import figures

    for x in marks.values():
        ax.axvline(x, color="0.55", linestyle=":", linewidth=1)
    taken = figures.line_boxes(ax)
    for label, x in marks.items():
        figures.place_text(ax, renderer, [
            dict(text=label, xy=(x, y), xycoords=ax.get_xaxis_transform(), xytext=(dx, 0), textcoords="offset points",
                 rotation=90, va=va, ha=ha, fontsize=figures.FONT_PT - 2, color="0.35")
            for y, va in ((0.97, "top"), (0.03, "bottom"), (0.5, "center"), (0.75, "center"), (0.25, "center"))
            for dx, ha in ((2, "left"), (-2, "right"))],
            taken=taken)
    return taken


def _covers(points: Mapping[float, float], xs: Sequence[float], ys: Sequence[float], *, near: float) -> bool:
    """A line through ``points`` passes within ``near`` of every (x, y): the two would be drawn one over the
    other."""
    return all(x in points and abs(points[x] - y) <= near for x, y in zip(xs, ys, strict=True))


def _ego_alone(groups: Mapping[tuple, Sequence[PointOutcome]]) -> list[tuple[float, str, str]]:
    """The ego-alone lines: (mIoU, label, colour), one per distinct score (to 0.05 points) of the series'
    single runs. A line serving several series is grey and names the values that set them apart from the
    other lines' series (none: 'ego alone (single agent)'); one serving a single series takes its colour."""
    by_value: dict[float, list[tuple[int, tuple]]] = {}
    for index, (key, members) in enumerate(groups.items()):
        own = [o.summary.miou_single for o in members if o.summary.miou_single is not None]
        if own:
            by_value.setdefault(round(sum(own) / len(own) / 0.05) * 0.05, []).append((index, key))
    every: dict[str, list] = {}
    for key in groups:
        for name, value in key:
            every.setdefault(name, []).append(value)
    lines = []
    for value, series in sorted(by_value.items(), reverse=True):
        parts = []
        for name in every:
            values = list(dict.fromkeys(v for _, key in series for n, v in key if n == name))
            if len(values) == 1 and len(set(map(repr, every[name]))) > 1:
                parts.append(_short(name, values[0]))
            elif len(values) < len(set(map(repr, every[name]))):
                parts.append(f"{AXES_BY_NAME[name].label} {'/'.join(_display(name, v) for v in values)}")
        colour = f"C{series[0][0] % 10}" if len(series) == 1 and len(groups) > 1 else "0.4"
        lines.append((value, "ego alone: " + ", ".join(parts) if parts else "ego alone (single agent)", colour))
    return lines


_EGO_DASHES = ("--", (0, (6, 2)), "-.", (0, (1, 2)))  # several ego-alone lines read apart in grey too


def _plot(outcomes: Sequence[PointOutcome], *, path: Path, x_of: Callable[[PointOutcome], float],
          grouped_by: Callable[[PointOutcome], tuple[tuple[str, Any], ...]], xlabel: str, title: str,
          note_of: Callable[[PointOutcome], str] = lambda o: "", log_x: bool = False,
          marks: Mapping[str, float] | None = None, marks_unit: str = "") -> Path:
    """mIoU of each series against x, a line joining its points, and the ego alone as dashed horizontal
    lines (``_ego_alone``). The y range is fitted to the scores, so a difference of a point reads; ``marks``:
    labelled x positions (vertical dotted lines) drawn where they fall inside the data's range, named in the
    title where they do not; ``note_of`` labels each point, beside it where the label covers nothing else.
    Written as ``path`` (300 dpi PNG) and its .pdf twin."""
    from vogs_cp.agents.tools import figures

    groups = _series(outcomes, x_of=x_of, grouped_by=grouped_by)
    fig, ax = figures.new_figure()
    scores, labels = [], []
    every = [o.summary.miou for members in groups.values() for o in members]
    near = 0.005 * ((max(every) - min(every)) if every else 0.0) or 1e-6  # about a pixel: drawn one over the other
    drawn: list[tuple[dict[float, float], Any]] = []
    for index, (key, members) in enumerate(groups.items()):
        look = figures.style(index)
        xs, ys = [x_of(o) for o in members], [o.summary.miou for o in members]
        under = next((line for points, line in drawn if _covers(points, xs, ys, near=near)), None)
        if under is not None:  # the same scores as a series drawn: its dashes let that one's colour show
            under.set_markersize(7)
        line, = ax.plot(xs, ys, linestyle="-" if under is None else (0, (4, 4)), marker=look["marker"],
                        color=look["color"], markersize=4, linewidth=1.4, label=_series_label(key, "") or "collaborative")
        drawn.append((dict(zip(xs, ys, strict=True)), line))
        scores += ys
        labels += [(x, y, note_of(o)) for x, y, o in zip(xs, ys, members, strict=True)]
    for index, (value, label, colour) in enumerate(_ego_alone(groups)):
        ax.axhline(value, color=colour, linestyle=_EGO_DASHES[index % len(_EGO_DASHES)], linewidth=1, label=label)
        scores.append(value)
    if log_x:
        figures.log_axis(ax.xaxis)
    ax.set_ylim(*figures.fitted_range(scores))
    ax.set_xlim(*ax.get_xlim())  # the data's range: the marks outside it are named, not drawn
    inside, outside = figures.marks_inside(dict(marks or {}), *ax.get_xlim())
    title = _plot_title(title, outcomes)
    if outside:
        title += "\noutside the plotted range: " + ", ".join(f"{k} {v:g}{marks_unit}" for k, v in outside.items())
    ax.set_title(figures.wrap(title), fontsize=figures.FONT_PT)
    ax.set_xlabel(xlabel, fontsize=figures.FONT_PT)
    ax.set_ylabel("mIoU (%)", fontsize=figures.FONT_PT)
    figures.legend_below(ax, title="collaborative, per series; horizontal dashed: the ego alone" if len(groups) > 1 else None)
    renderer = figures.freeze_layout(fig)
    taken = _draw_marks(ax, renderer, inside)
    seen: set[tuple[str, str]] = set()  # a note that several series share at one x (2 digits) is written once
    unique = [(x, y, n) for x, y, n in labels if n and not ((n, f"{x:.2g}") in seen or seen.add((n, f"{x:.2g}")))]
    figures.place_labels(ax, renderer, unique, taken=taken)
    if not groups:
        ax.text(0.5, 0.5, "no point has a score", transform=ax.transAxes, ha="center", va="center", color="0.4")
    return figures.save(fig, path)[0]


def write_plots(outcomes: Sequence[PointOutcome], *, out: str | Path, axes: Mapping[str, Sequence[Any]]) -> list[Path]:
    """The plots whose parameter was swept with more than one value (the files of PLOT_FILES)."""
    out = Path(out)
    many = {name for name, values in axes.items() if len(values) > 1}
    if "scenarios" in many:  # the plots show the settings accumulated over the scenarios
        outcomes, many = accumulate_scenarios(outcomes), many - {"scenarios"}

    def others(excluded: set[str], *, lead: Callable[[PointOutcome], tuple] = lambda o: ()):
        # one series per combination of the other axes that take more than one value
        return lambda o: lead(o) + tuple((n, v) for n, v in o.point.values if n in many and n not in excluded)

    written = []
    if many & {"budgets", "codecs", "gaussians"}:
        if many & {"budgets", "gaussians"}:  # a curve per codec along the budgets or Gaussians
            grouped = others({"budgets", "gaussians", "codecs"}, lead=lambda o: (("codecs", o.point.config.codec),))
            labelled = ("budgets", "gaussians")
        else:  # only the codecs move along x: a line joins them, each point named
            grouped, labelled = others({"codecs"}), ("codecs",)
        written.append(_plot(
            outcomes, path=out / PLOT_FILES["mb"], x_of=lambda o: o.summary.mean_bytes_per_message / 1e6,
            grouped_by=grouped, xlabel="MB per message (log scale)", log_x=True, marks=PAPER_VOLUMES_MB,
            marks_unit=" MB",
            title="mIoU against communication volume" + (" (labels: Gaussians per agent)" if "gaussians" in many else ""),
            note_of=lambda o: ", ".join(str(v) if n in ("gaussians", "codecs") else _short(n, v)
                                        for n, v in o.point.values if n in many and n in labelled)))
    if "latencies" in many:
        deadlines = sorted({float(o.point.config.deadline_ms) for o in outcomes})
        written.append(_plot(
            outcomes, path=out / PLOT_FILES["latency"], x_of=lambda o: o.point.value("latencies"),
            grouped_by=others({"latencies"}), xlabel="link latency (ms)", title="mIoU against latency",
            marks={f"fusion deadline {d:g} ms": d for d in deadlines}, marks_unit=" ms"))
    if "pose_noise" in many:
        written.append(_plot(
            outcomes, path=out / PLOT_FILES["pose_noise"], x_of=lambda o: o.point.value("pose_noise")[0],
            grouped_by=others({"pose_noise"}), xlabel="pose-noise sigma (m; yaw in deg)",
            title="mIoU against pose noise"))
    return written


def write_report(outcomes: Sequence[PointOutcome], *, out: str | Path, axes: Mapping[str, Sequence[Any]],
                 command: str | None = None) -> list[Path]:
    """sweep.csv, sweep.md (headed by ``command`` when given) and the plots; -> the files written."""
    out = Path(out)
    return [write_csv(outcomes, out / "sweep.csv"), write_markdown(outcomes, out / "sweep.md", command=command),
            *write_plots(outcomes, out=out, axes=axes)]


