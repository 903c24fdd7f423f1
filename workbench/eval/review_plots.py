"""The plots of `workbench eval report` (workbench/eval/review.py): PNG files drawn on matplotlib's Agg canvas
with a bare Figure (no pyplot, no global backend state), each written atomically; every function returns the file's
name for the Markdown link."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from workbench.files import write_bytes_atomic


def rock_counts(rows: dict) -> list[int]:
    return sorted(int(k.split("_")[1]) for k in rows if k.startswith("rocks_"))


COLOURS = {"pcl": "tab:blue", "img": "tab:orange", "pcl+img": "tab:green"}
OUTCOME_COLOURS = {
    "success": "tab:green",
    "post_contact_slip": "tab:orange",
    "true_no_contact": "tab:gray",
    "pre_contact_slip": "tab:red",
    "no_contact": "silver",
}


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    write_bytes_atomic(path, buffer.getvalue())
    return path.name


def plot_counts(metrics: dict, paper: dict[str, dict], path: Path) -> str:
    """Segmented count vs true rock count per branch (mean ± std), the ideal y = x and the paper's points."""
    fig = _figure(6.0, 4.2)
    ax = fig.add_subplot()
    top = 1
    for branch, rows in metrics.items():
        rocks = rock_counts(rows) if isinstance(rows, dict) else []
        if not rocks:
            continue
        colour = COLOURS.get(branch)
        means = [rows[f"rocks_{n}"]["avg_count"] for n in rocks]
        stds = [rows[f"rocks_{n}"].get("avg_count_std") or 0.0 for n in rocks]
        ax.errorbar(rocks, means, yerr=stds, marker="o", capsize=3, color=colour, label=f"ours {branch}")
        ours_paper = [(n, paper[branch][n][0]) for n in rocks if n in paper.get(branch, {})]
        if ours_paper:
            xs, ys = zip(*ours_paper, strict=True)
            ax.plot(xs, ys, linestyle=":", marker="x", markersize=8, color=colour, label=f"paper {branch}")
        top = max(top, *rocks)
    ax.plot([0, top + 0.5], [0, top + 0.5], color="black", linewidth=0.8, linestyle="--", label="ideal (y = x)")
    ax.set(xlabel="rocks on the grate", ylabel="segmented rocks per frame", title="Segmented count vs rocks")
    ax.set_xlim(0.5, top + 0.5)
    ax.set_ylim(0, top + 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_poses(by_generator: dict[str, dict], paper: dict, path: Path) -> str:
    """Average pose count and |pitch| vs rocks per source (surface solid, centroid dashed), the paper's points."""
    fig = _figure(10.0, 4.0)
    ax_count, ax_pitch = fig.subplots(1, 2)
    for generator, metrics in by_generator.items():
        style = "-" if generator == "surface" else "--"
        for source, rows in metrics.items():
            rocks = rock_counts(rows)
            colour = COLOURS.get(source)
            label = f"{generator} {source}"
            count = [rows[f"rocks_{n}"]["avg_count"] for n in rocks]
            pitch = [rows[f"rocks_{n}"]["avg_abs_pitch_deg"] for n in rocks]
            ax_count.plot(rocks, count, linestyle=style, marker="o", color=colour, label=label)
            ax_pitch.plot(
                rocks, [float("nan") if p is None else p for p in pitch], linestyle=style, marker="o", color=colour
            )
            if generator == "surface" and source in paper:
                shown = [n for n in rocks if n in paper[source]]
                ax_count.plot(
                    shown,
                    [paper[source][n][0] for n in shown],
                    "x",
                    markersize=8,
                    color=colour,
                    label=f"paper {source}",
                )
                ax_pitch.plot(shown, [paper[source][n][1] for n in shown], "x", markersize=8, color=colour)
    ax_count.set(xlabel="rocks on the grate", ylabel="output poses per frame", title="Pose count vs rocks")
    ax_pitch.set(xlabel="rocks on the grate", ylabel="mean |pitch| [deg]", title="|pitch| vs rocks")
    ax_pitch.set_ylim(bottom=0)
    for ax in (ax_count, ax_pitch):
        ax.grid(alpha=0.3)
    ax_count.legend(fontsize=7)
    return _save(fig, path)


SPLIT_OUTCOMES = ("success", "post_contact_slip", "true_no_contact", "pre_contact_slip")  # adding up to 100 %


def plot_pressing(methods: dict, paper: dict, labels: dict[str, str], path: Path) -> str:
    """Outcome shares per method as stacked bars, the paper's real-world assessments first."""
    bars: list[tuple[str, dict[str, float]]] = [
        (
            "paper qn.",
            {
                "success": paper["success"][0],
                "post_contact_slip": paper["post_contact_slip"][0],
                "no_contact": paper["no_contact"][0],
            },
        ),
        ("paper ql.", {o: paper[o][1] for o in SPLIT_OUTCOMES}),
    ]
    for name, m in methods.items():
        shares = {
            o: m["pct"].get(o) or 0.0 for o in ("success", "post_contact_slip", "true_no_contact", "pre_contact_slip")
        }
        bars.append((f"{name}\n({m['trials']} trials)", shares))
    fig = _figure(max(7.0, 1.2 * len(bars) + 1.6), 4.4)
    ax = fig.add_subplot()
    shown: set[str] = set()
    for i, (_, shares) in enumerate(bars):
        bottom = 0.0
        order = SPLIT_OUTCOMES
        if "true_no_contact" not in shares:  # the paper's quantitative column does not split "no contact"
            order = ("success", "post_contact_slip", "no_contact")
        for outcome in order:
            value = shares.get(outcome, 0.0)
            label = "No contact (not split)" if outcome == "no_contact" else labels[outcome].replace("->", "").strip()
            label = None if outcome in shown else label
            ax.bar(i, value, bottom=bottom, color=OUTCOME_COLOURS[outcome], label=label, edgecolor="white")
            shown.add(outcome)
            bottom += value
    ax.set_xticks(range(len(bars)), [b[0] for b in bars], fontsize=8)
    ax.set(ylabel="share of trials [%]", title="Pressing outcomes per method", ylim=(0, 100))
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return _save(fig, path)


def plot_incidence(methods: dict, friction_deg: float, labels: dict[str, str], path: Path) -> str:
    """Each trial's incidence on the true surface against its outcome, a row per method, the friction angle drawn:
    whether the failures are the steep faces, as the paper's argument for surface poses says."""
    fig = _figure(8.0, 0.8 * len(methods) + 1.6)
    ax = fig.add_subplot()
    shown: set[str] = set()
    for row, m in enumerate(methods.values()):
        for outcome in SPLIT_OUTCOMES:
            angles = [t["incidence_deg"] for t in m.get("trials_detail", []) if t["outcome"] == outcome]
            angles = [a for a in angles if a is not None]
            if not angles:
                continue
            jitter = 0.25 * (np.arange(len(angles)) % 5 - 2) / 2  # spread equal angles across the row
            label = None if outcome in shown else labels[outcome].replace("->", "").replace(" rate", "").strip()
            ax.scatter(angles, row + jitter, s=14, color=OUTCOME_COLOURS[outcome], label=label, alpha=0.8)
            shown.add(outcome)
    ax.axvline(friction_deg, color="black", linestyle="--", linewidth=1, label=f"friction angle {friction_deg:.1f} deg")
    ax.set_yticks(range(len(methods)), list(methods), fontsize=8)
    ax.set(xlabel="incidence on the true surface [deg]", title="Outcome against incidence, per trial")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return _save(fig, path)


def plot_stages(stages: dict, path: Path, step: dict | None = None) -> str:
    """Per stage, the p50 latency as a bar and the p95 as a whisker; the whole step's in the title."""
    names = list(stages)[::-1]
    p50 = [stages[n]["ms_p50"] for n in names]
    p95 = [stages[n]["ms_p95"] for n in names]
    fig = _figure(7.0, 0.3 * len(names) + 1.2)
    ax = fig.add_subplot()
    ax.barh(names, p50, color="tab:blue", label="p50")
    ax.errorbar(p95, names, fmt="|", color="black", markersize=10, label="p95")
    ax.hlines(names, p50, p95, color="black", linewidth=0.8)
    title = "Stage latencies (p50 bar, p95 tick)"
    if step:
        title += f"; whole step p50 {step['ms_p50']:.0f} ms, p95 {step['ms_p95']:.0f} ms"
    ax.set(xlabel="ms per frame", title=title)
    ax.tick_params(axis="y", labelsize=8)
    ax.grid(axis="x", alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return _save(fig, path)
