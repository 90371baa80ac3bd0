"""The report of a sweep: `sweep.csv` (one row per point), `sweep.md` (the table, headed by the command)
and the PNG plots (mIoU against MB per message, latency, pose noise) of the axes swept with several values."""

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
PAPER_VOLUMES_MB = {"paper, 25,600 Gaussians": 1.07, "paper, 6,400 Gaussians": 0.27, "CoHFF": 0.78}


def _plot_title(title: str, outcomes: Sequence[PointOutcome]) -> str:
    """The plot's title and a second line naming the encoder, fusion, scenario and frames of the runs."""
    done = [o.summary for o in outcomes if o.summary is not None]
    if not done:
        return title
    first = done[0]
    encoders = sorted({s.encoder for s in done})
    fusions = sorted({s.fusion for s in done})
    oracle = " (LiDAR oracle, not vision-only)" if encoders == ["oracle"] else ""
    names = first.resolved.get("scenarios")  # several, accumulated (accumulate_scenarios)
    where = f"{len(names)} scenarios" if names else f"scenario {first.resolved.get('scenario')}"
    return (f"{title}\nencoder {', '.join(encoders)}{oracle}, fusion {', '.join(fusions)}, "
            f"{where}, {first.frames} frames")


def _plot(outcomes: Sequence[PointOutcome], *, path: Path, x_of: Callable[[PointOutcome], float],
          grouped_by: Callable[[PointOutcome], tuple[tuple[str, Any], ...]], xlabel: str, title: str,
          note_of: Callable[[PointOutcome], str] = lambda o: "", log_x: bool = False,
          marks: Mapping[str, float] | None = None) -> Path:
    """mIoU of each series against x, as markers (a point per run: no line suggests values between settings
    that were never run), and the ego alone as a horizontal line (one grey line when it is the same for all
    series). The y axis starts at 0, so a gain reads at its true size. ``marks``: labelled x positions
    (vertical dotted lines); ``note_of`` labels each point."""
    from matplotlib.figure import Figure

    groups: dict[tuple, list[PointOutcome]] = {}
    for outcome in outcomes:
        if outcome.summary is not None and outcome.summary.miou is not None:
            groups.setdefault(grouped_by(outcome), []).append(outcome)
    singles = [o.summary.miou_single for members in groups.values() for o in members]
    known = [v for v in singles if v is not None]
    one_single = bool(known) and max(known) - min(known) < 0.05
    fig = Figure(figsize=(7.0, 4.6), dpi=100)
    ax = fig.add_subplot()
    top = max([o.summary.miou for m in groups.values() for o in m] + known + [1.0])
    noted: set[tuple[str, str]] = set()  # a note that several series share at one x (2 digits) is written once
    for index, (key, members) in enumerate(groups.items()):
        colour = f"C{index % 10}"
        members = sorted(members, key=x_of)
        xs = [x_of(o) for o in members]
        ys = [o.summary.miou for o in members]
        ax.plot(xs, ys, "o", color=colour, label=_series_label(key, "collaborative"))
        for x, y, outcome in zip(xs, ys, members, strict=True):
            note = note_of(outcome)
            if note and (note, f"{x:.2g}") not in noted:
                noted.add((note, f"{x:.2g}"))
                ax.annotate(note, (x, y), textcoords="offset points", xytext=(4, 4), fontsize=7, color="0.3")
        own = [o.summary.miou_single for o in members if o.summary.miou_single is not None]
        if not one_single and own:
            ax.axhline(sum(own) / len(own), color=colour, linestyle="--", alpha=0.6,
                       label=_series_label(key, "ego alone"))
    if one_single:
        ax.axhline(sum(known) / len(known), color="0.4", linestyle="--", label="ego alone (single agent)")
    for label, x in (marks or {}).items():
        ax.axvline(x, color="0.55", linestyle=":", linewidth=1)
        ax.annotate(label, (x, top * 0.45), rotation=90, fontsize=7, color="0.35", va="bottom",
                    textcoords="offset points", xytext=(2, 0))
    if log_x:
        ax.set_xscale("log")
    ax.set_ylim(0, top * 1.12)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("mIoU (%)")
    ax.set_title(_plot_title(title, outcomes), fontsize=9)
    ax.grid(True, alpha=0.3, which="both")
    if groups:
        ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    fig.savefig(path, format="png")
    return path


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
        written.append(_plot(
            outcomes, path=out / PLOT_FILES["mb"], x_of=lambda o: o.summary.mean_bytes_per_message / 1e6,
            grouped_by=others({"budgets", "gaussians", "codecs"}, lead=lambda o: (("codecs", o.point.config.codec),)),
            xlabel="MB per message (log scale)", log_x=True, marks=PAPER_VOLUMES_MB,
            title="mIoU against communication volume" + (" (labels: Gaussians per agent)" if "gaussians" in many else ""),
            note_of=lambda o: ", ".join(str(v) if n == "gaussians" else _short(n, v) for n, v in o.point.values
                                        if n in many and n in ("budgets", "gaussians"))))
    if "latencies" in many:
        written.append(_plot(
            outcomes, path=out / PLOT_FILES["latency"], x_of=lambda o: o.point.value("latencies"),
            grouped_by=others({"latencies"}), xlabel="link latency (ms)", title="mIoU against latency"))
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


