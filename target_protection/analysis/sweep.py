"""The table and figure of a parameter sweep: one row per grid point, headline metrics from its summary.

Columns of ``sweep.csv``: the swept keys (``scenario`` for the scenario axis), ``label`` (the grid
point's folder), then :data:`HEADLINE`: means over runs (per-Defender values averaged first) unless
the name says otherwise; empty where a metric does not apply (no run reached that phase).
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.lines import Line2D


def _metric(key: str, stat: str = "mean") -> Callable[[Mapping[str, Any]], Any]:
    def get(summary: Mapping[str, Any]) -> Any:
        entry = summary["metrics"].get(key)
        return None if entry is None else entry[stat]

    return get


def _pcrb(phase: str, field: str) -> Callable[[Mapping[str, Any]], Any]:
    def get(summary: Mapping[str, Any]) -> Any:
        entry = summary["pcrb"][phase][field]
        return None if entry is None else entry["mean"]

    return get


def _collisions(summary: Mapping[str, Any]) -> Any:
    entry = summary["metrics"].get("collisions")
    return None if entry is None else round(entry["mean"] * entry["runs"])


HEADLINE: dict[str, Callable[[Mapping[str, Any]], Any]] = {
    "runs": lambda s: s["runs"],
    "success_rate": lambda s: s["success_rate"],
    "breached": lambda s: s["outcomes"]["breached"],
    "phase1_target_rmse_m": _metric("phase1.target_rmse_m"),
    "phase1_target_rmse_max_m": _metric("phase1.target_rmse_m", "max"),
    "phase1_pcrb_rmse_m": _pcrb("phase1", "bound_rmse_m"),
    "phase1_pcrb_efficiency": _pcrb("phase1", "efficiency"),
    "phase1_pcrb_moving_efficiency": _pcrb("phase1", "moving_efficiency"),
    "phase2_target_rmse_m": _metric("phase2.target_rmse_m"),
    "phase2_pcrb_rmse_m": _pcrb("phase2", "bound_rmse_m"),
    "phase2_pcrb_efficiency": _pcrb("phase2", "efficiency"),
    "phase1_gap_rmse_deg": _metric("phase1.phase_gap_rmse_deg"),
    "phase2_gap_rmse_deg": _metric("phase2.phase_gap_rmse_deg"),
    "phase1_containment": _metric("phase1.containment_fraction"),
    "phase2_containment": _metric("phase2.containment_fraction"),
    "phase1_min_distance_min_m": _metric("phase1.min_defender_distance_m", "min"),
    "collisions_total": _collisions,
    "detection_latency_s": _metric("detection_latency_s"),
    "nees_in_band": lambda s: s["consistency"]["nees_in_band_fraction"],
    "nis_in_band": lambda s: s["consistency"]["nis_in_band_fraction"],
}
"""Headline column → how it is read from a grid point's ``summary.json``."""

PANELS = (("phase1_target_rmse_m", "phase1_pcrb_rmse_m", "Phase 1 target RMSE (m), PCRB dashed"),
          ("phase2_target_rmse_m", "phase2_pcrb_rmse_m", "Phase 2 target RMSE (m), PCRB dashed"),
          ("phase1_gap_rmse_deg", None, "Phase 1 phase-gap RMSE (°)"),
          ("success_rate", None, "success rate"))
"""Figure panels: (column, dashed companion column or None, axis title)."""


def sweep_rows(keys: Sequence[str], labels: Sequence[str],
               summaries: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """One row per grid point: the swept values (from each summary's ``sweep``), the label, the headline."""
    rows = []
    for label, summary in zip(labels, summaries, strict=True):
        row: dict[str, Any] = {key: summary["sweep"][key] for key in keys}
        row["label"] = label
        row.update({column: get(summary) for column, get in HEADLINE.items()})
        rows.append(row)
    return rows


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, str):
        return value
    if isinstance(value, float):
        return repr(value)
    return json.dumps(value, separators=(",", ":"))


def sweep_csv(rows: Sequence[Mapping[str, Any]]) -> str:
    """The CSV text of :func:`sweep_rows` (header line first; floats exact, lists as JSON, empty for None)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(list(rows[0]))
    for row in rows:
        writer.writerow([_cell(v) for v in row.values()])
    return buffer.getvalue()


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _short(key: str, keys: Sequence[str]) -> str:
    """A dotted key's last part when no other key ends the same way."""
    tail = key.rsplit(".", 1)[-1]
    return tail if sum(k.rsplit(".", 1)[-1] == tail for k in keys) == 1 else key


def sweep_figure(keys: Sequence[str], rows: Sequence[Mapping[str, Any]]) -> bytes:
    """PNG of :data:`PANELS` against the first swept key (numeric axis if every value is a number, else
    one position per value), one line (colour) per combination of the other keys; bounds dashed."""
    first, others = keys[0], list(keys[1:])
    values = list(dict.fromkeys(_cell(row[first]) for row in rows))
    numeric = all(_is_number(row[first]) for row in rows)
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for row in rows:
        name = ", ".join(f"{_short(k, keys)}={_cell(row[k])}" for k in others) or "all"
        groups.setdefault(name, []).append(row)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), constrained_layout=True)
    for ax, (column, companion, title) in zip(axes.flat, PANELS, strict=True):
        drawn = False
        for index, members in enumerate(groups.values()):
            colour = colours[index % len(colours)]
            ordered = sorted(members, key=lambda r: r[first]) if numeric else members
            x = [r[first] if numeric else values.index(_cell(r[first])) for r in ordered]
            for col, style in ((column, "-o"), (companion, "--")):
                points = [(xi, r[col]) for xi, r in zip(x, ordered, strict=True) if col and r[col] is not None]
                if points:
                    ax.plot(*zip(*points, strict=True), style, color=colour, markersize=4)
                    drawn = True
        ax.set_title(title, fontsize="medium")
        ax.set_xlabel(first)
        if not drawn:
            ax.text(0.5, 0.5, "no run reached this", ha="center", va="center", transform=ax.transAxes)
            ax.set_xticks([])
            ax.set_yticks([])
        elif numeric:
            ticks = sorted({float(r[first]) for r in rows})
            ax.set_xticks(ticks, [f"{t:g}" for t in ticks], rotation=30 if len(ticks) > 6 else 0)
        else:
            ax.set_xticks(range(len(values)), values, rotation=30, ha="right")
        ax.grid(True, alpha=0.3)
    if others:
        handles = [Line2D([], [], color=colours[i % len(colours)], marker="o", markersize=4)
                   for i in range(len(groups))]
        fig.legend(handles, list(groups), loc="outside right upper", fontsize="small")
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    return buffer.getvalue()
