"""The reports of ``activeface eval table1|table2``: JSON, markdown and a plot, each row beside the
paper's published numbers (``activeface/data/paper_tables.json``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from activeface.training.rows import METHODS, PAPER_ROWS

ABOVE_ORACLE_WHY = (
    "the oracle's confidences come from the render cache's face-window recognitions, the "
    "episodes' from live full-frame recognitions; at one pose the two differ by a median 0.022 "
    "(docs/benchmarks.md, bench cache), so a row can pass the oracle by about that much"
)


def paper_cells(table: str) -> dict[tuple[float, float], dict[str, float]]:
    """The paper's published confidence per (start distance m, start angle deg) and its row
    names (``activeface/data/paper_tables.json``; table 1 starts at angle 0)."""
    from importlib.resources import files

    data = json.loads(files("activeface").joinpath("data/paper_tables.json").read_text())
    cells: dict[tuple[float, float], dict[str, float]] = {}
    for distance, entry in data[table]["by_distance_m"].items():
        by_angle = entry if table == "table2" else {"0": entry}
        for angle, values in by_angle.items():
            cells[(float(distance), float(angle))] = {k: float(v) for k, v in values.items()}
    return cells


def _rows(report: dict[str, Any]) -> list[str]:
    return [m for m in METHODS if m in report]


def write_markdown(report: dict[str, Any], path: Path) -> None:
    meta = report["meta"]
    methods = _rows(report)
    setup = meta["grid"]["setup"]
    paper = paper_cells(meta["table"])
    paper_rows = [m for m in methods if m in PAPER_ROWS]
    lines = [
        f"{meta['table'].replace('table', 'Table ')} (setup {setup}, {meta['transport']}): "
        f"confidence reached (success rate) per start, {len(meta['people'])} people never "
        f"trained on (seed {meta['humans_seed']}), gallery of {len(meta['gallery_people'])}, "
        f"{meta['episodes_per_cell']} episode(s) per person and cell, {meta['max_steps']} steps. "
        "Paper: the published numbers (its rule-based agent is rule_paper).",
        "",
        "| start | " + " | ".join(methods) + " | "
        + " | ".join(f"paper {m}" for m in paper_rows) + " |",
        "| --- |" + " --- |" * (len(methods) + len(paper_rows)),
    ]  # fmt: skip
    by_start = {
        m: {(c["distance_m"], c["angle_deg"]): c for c in report[m]["cells"]} for m in methods
    }
    for cell in report[methods[0]]["cells"]:
        start = f"{cell['distance_m']:g} m" + (f", {cell['angle_deg']:g}°" if setup == 2 else "")
        key = (cell["distance_m"], cell["angle_deg"])
        values = [
            "-"
            if key not in by_start[m]
            else f"{by_start[m][key]['confidence']:.2f} ({by_start[m][key]['success_rate']:.0%})"
            for m in methods
        ]
        published = paper.get((float(cell["distance_m"]), float(cell["angle_deg"])))
        values += [
            "-" if published is None else f"{published[PAPER_ROWS[m]]:.2f}" for m in paper_rows
        ]
        lines.append(f"| {start} | " + " | ".join(values) + " |")
    lines.append(
        "| **mean** | "
        + " | ".join(f"**{report[m]['mean_confidence']:.2f}**" for m in methods)
        + " |" * (len(paper_rows) + 1)
    )
    lines.append(
        "| 95 % interval | "
        + " | ".join(_interval_text(report[m]) for m in methods)
        + " |" * (len(paper_rows) + 1)
    )
    episodic = [m for m in methods if m != "oracle"]
    for label, field_name, form in (
        ("recognizer calls / episode", "recognizer_calls_per_episode", "{:.1f}"),
        ("controller ms / frame", "controller_ms_mean", "{:.2f}"),
        ("decisions / s", "decisions_per_s", "{:,.0f}"),
    ):
        values = [
            form.format(report[m][field_name])
            if m in episodic and report[m][field_name] is not None
            else "-"
            for m in methods
        ]
        lines.append(f"| {label} | " + " | ".join(values) + " |" * (len(paper_rows) + 1))
    above = meta.get("above_oracle", [])
    if above:
        cells = "; ".join(
            f"{a['method']} at {a['distance_m']:g} m"
            + (f", {a['angle_deg']:g}°" if setup == 2 else "")
            + f": {a['confidence']:.3f} vs {a['oracle']:.3f}"
            for a in above
        )
        lines += ["", f"Above the oracle: {cells}. Why: {ABOVE_ORACLE_WHY}."]
    comparisons = report.get("proposed", {}).get("paired", {})
    if comparisons:
        lines += [
            "",
            "proposed against each row on the same scenes and starts (confidence difference "
            "per episode; interval: 95 % bootstrap over people and episodes):",
            "",
            "| against | wins | ties | losses | mean difference | 95 % interval |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for other, comparison in comparisons.items():
            low, high = comparison["mean_difference_ci95"]
            lines.append(
                f"| {other} | {comparison['wins']} | {comparison['ties']} | "
                f"{comparison['losses']} | {comparison['mean_difference']:+.3f} | "
                f"[{low:+.3f}, {high:+.3f}] |"
            )
    lines += ["", f"Wall time: {meta['wall_s']:.0f} s."]
    path.write_text("\n".join(lines) + "\n")


def _interval_text(row: dict[str, Any]) -> str:
    low, high = row["mean_ci95"]
    return f"[{low:.2f}, {high:.2f}]"


def _plot_means(
    ax: Any, report: dict[str, Any], methods: list[str], colors: dict[str, str]
) -> None:
    """Each row's mean confidence with its 95 % interval as error bars."""
    means = [report[m]["mean_confidence"] for m in methods]
    intervals = [
        report[m].get("mean_ci95", [mean, mean]) for m, mean in zip(methods, means, strict=True)
    ]
    below = [max(0.0, mean - low) for mean, (low, _) in zip(means, intervals, strict=True)]
    above = [max(0.0, high - mean) for mean, (_, high) in zip(means, intervals, strict=True)]
    ax.bar(methods, means, yerr=[below, above], capsize=4, color=[colors[m] for m in methods])
    ax.set_ylim(0, 1)
    ax.set_ylabel("mean confidence (95 % interval)")
    ax.tick_params(axis="x", labelrotation=30)
    ax.grid(alpha=0.3, axis="y")


def write_plot(report: dict[str, Any], path: Path) -> None:
    """Each row's confidence per start, the paper's published rows dashed in the same colour."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    meta = report["meta"]
    methods = _rows(report)
    paper = paper_cells(meta["table"])
    colors = {m: f"C{i}" for i, m in enumerate(METHODS)}

    def published(method: str, cells: list[dict[str, Any]]) -> list[float] | None:
        values = [paper.get((float(c["distance_m"]), float(c["angle_deg"]))) for c in cells]
        if method not in PAPER_ROWS or any(v is None for v in values):
            return None
        return [v[PAPER_ROWS[method]] for v in values if v is not None]

    if meta["grid"]["setup"] == 1:
        fig, (ax, means_ax) = plt.subplots(
            1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [2, 1]}
        )
        for method in methods:
            cells = report[method]["cells"]
            distances = [c["distance_m"] for c in cells]
            ax.plot(distances, [c["confidence"] for c in cells], marker="o", label=method,
                    color=colors[method])  # fmt: skip
            values = published(method, cells)
            if values is not None:
                ax.plot(distances, values, linestyle="--", color=colors[method], alpha=0.6,
                        label=f"{method} (paper)")  # fmt: skip
        ax.set_xlabel("start distance (m)")
        ax.set_ylabel("confidence reached")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title("Table I (setup 1): confidence vs start distance (dashed: paper)")
    else:
        distances = meta["grid"]["distances_m"]
        fig = plt.figure(figsize=(4 * (len(distances) + 1), 4))
        axes = [
            fig.add_subplot(1, len(distances) + 1, index + 1, projection="polar")
            for index in range(len(distances))
        ]
        means_ax = fig.add_subplot(1, len(distances) + 1, len(distances) + 1)
        for ax, distance_m in zip(axes, distances, strict=True):
            for method in methods:
                cells = [c for c in report[method]["cells"] if c["distance_m"] == distance_m]
                angles = np.radians([c["angle_deg"] for c in cells] + [cells[0]["angle_deg"]])
                values = [c["confidence"] for c in cells] + [cells[0]["confidence"]]
                ax.plot(angles, values, marker="o", label=method, color=colors[method])
                paper_values = published(method, cells)
                if paper_values is not None:
                    ax.plot(angles, paper_values + paper_values[:1], linestyle="--",
                            color=colors[method], alpha=0.6)  # fmt: skip
            ax.set_ylim(0, 1)
            ax.set_title(f"start {distance_m:g} m")
        axes[-1].legend(loc="lower right", bbox_to_anchor=(1.3, -0.1))
        fig.suptitle(
            "Table II (setup 2): confidence vs start angle (0° = in front of the face; "
            "dashed: paper)"
        )
    _plot_means(means_ax, report, methods, colors)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_json(report: dict[str, Any], path: Path) -> None:
    path.write_text(json.dumps(report, indent=1, allow_nan=False))
