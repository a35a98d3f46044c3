"""The tables (``bench.md``) and plots (``rr_vs_overlap.png``, ``rr_vs_moved.png``) of ``prose
bench``, made from its ``bench.json`` document (``prose.eval.bench.build_report``) alone.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from prose.eval.synth import SynthConfig


def has_matplotlib() -> bool:
    """Whether the plots can be drawn here (matplotlib is in prose[dev])."""
    return importlib.util.find_spec("matplotlib") is not None


def _pct(v: float | None) -> str:
    return "—" if v is None or not np.isfinite(v) else f"{v * 100:.0f} %"


def _num(v: float | None, fmt: str = ".2f") -> str:
    return "—" if v is None or not np.isfinite(v) else format(v, fmt)


def _cm(v: float | None) -> str:
    return _num(None if v is None else v * 100, ".1f")


def _cpu_lines(summary_all: dict) -> list[str]:
    """CPU seconds per stage: on a shared machine wall time follows the load, CPU time much less."""
    out = ["", "### Mean CPU seconds per stage (user + system; PROSE; process: the whole step, imports included)", ""]
    for m, s in summary_all.items():
        if "stage_cpu_s" in s:
            out.append(
                f"- {m}: "
                + ", ".join(f"{k} {_num(v)}" for k, v in s["stage_cpu_s"].items())
                + f"; stages {_num(s['total_cpu_s'])}; process {_num(s['process_cpu_s'])}"
            )
    return out


def format_report(report: dict) -> str:
    """Markdown: registration per level and method, correspondence for PROSE, stage times, and
    the pairs PROSE failed while a baseline succeeded."""
    lines = [
        "| difficulty | method | pairs | RR | VR | RRE mean / median (°) | RTE mean / median (cm) | time (s) | peak "
        "RSS (MB) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    blocks = [(lv, report["summary"][lv]) for lv in report["levels"]]
    if len(blocks) > 1:
        blocks.append(("all", report["summary_all"]))
    for lv, per_method in blocks:
        for m, s in per_method.items():
            lines.append(
                f"| {lv} | {m} | {s['pairs']} | {_pct(s['RR'])} | {_pct(s['VR'])} | "
                f"{_num(s['RRE_mean_deg'])} / {_num(s['RRE_median_deg'])} | "
                f"{_cm(s['RTE_mean_m'])} / {_cm(s['RTE_median_m'])} | "
                f"{_num(s['total_s'], '.1f')} | {_num(s['peak_rss_mb'], '.0f')} |"
            )
    for m, st in report["methods"].items():
        if not st["available"]:
            lines.append(f"| all | {m} | — | not available | | | | | |")
    out = ["### Registration", "", *lines]
    prose = [m for m, st in report["methods"].items() if st["available"] and st["kind"] == "prose"]
    if prose:
        out += [
            "",
            "### Correspondence (every reported match; in brackets: those supporting the transform)",
            "",
            "| difficulty | method | NP | NR | F1 | CR |",
            "|---|---|---|---|---|---|",
        ]
        for lv, per_method in blocks:
            for m in prose:
                c, s = per_method[m]["correspondence"], per_method[m]["correspondence_selected"]
                out.append(
                    f"| {lv} | {m} | "
                    + " | ".join(f"{_pct(c[k])} ({_pct(s[k])})" for k in ("NP", "NR", "F1", "CR"))
                    + " |"
                )
        out += _change_table(blocks, prose)
    out += ["", "### Mean seconds per stage (all pairs; PROSE: both captures added together)", ""]
    for m, s in report["summary_all"].items():
        out.append(
            f"- {m}: " + ", ".join(f"{k} {_num(v)}" for k, v in s["stage_s"].items()) + f"; total {_num(s['total_s'])}"
        )
    out += _cpu_lines(report["summary_all"])
    out += ["", "### Pairs PROSE did not register while a baseline did", ""]
    out += [
        f"- {e['pair']} ({e['method']}): "
        + (f"invalid ({e['reason']})" if not e["valid"] else f"RRE {e['rre_deg']:.1f}°, RTE {e['rte_m'] * 100:.0f} cm")
        + f"; registered by {', '.join(e['baselines_registered'])}"
        for e in report["explain"]
    ] or ["- none"]
    return "\n".join(out)


def _change_table(blocks: list, prose: list[str]) -> list[str]:
    """Change detection per level (synthetic pairs): moved and removed precision / recall, pooled
    over the pairs (correct / reported, found / findable), and the added entries per pair."""
    rows = []
    for lv, per_method in blocks:
        for m in prose:
            c = per_method[m].get("changes")
            if not c or not c["pairs"]:
                continue
            cells = [
                f"{_pct(c[k]['P'])} ({c[k]['correct']}/{c[k]['predicted']}) | {_pct(c[k]['R'])} "
                f"({c[k]['found']}/{c[k]['gt']})"
                for k in ("moved", "removed")
            ]
            rows.append(f"| {lv} | {m} | {cells[0]} | {cells[1]} | {_num(c['added_per_pair'])} |")
    if not rows:
        return []
    return [
        "",
        "### Change detection (pooled over pairs: correct / reported, found / findable)",
        "",
        "| difficulty | method | moved P | moved R | removed P | removed R | added / pair |",
        "|---|---|---|---|---|---|---|",
        *rows,
    ]


def _axis_values(report: dict, axis: str, key: str) -> list[tuple[float, str]]:
    """(value of SynthConfig field ``key``, level) for the synthetic levels on ``axis``."""
    default = getattr(SynthConfig(), key)
    out = {}
    for r in report["pairs"]:
        if r["kind"] == "synthetic" and r["axis"] in (axis, None):
            out[r["level"]] = float((r["synth"] or {}).get(key, default))
    return sorted((v, lv) for lv, v in out.items())


def write_plots(report: dict, out: Path) -> list[Path]:
    """RR vs overlap and RR vs moved objects, one line per method (PNG, matplotlib Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for axis, key, xlabel, name in (
        ("overlap", "overlap", "target shared view (overlap)", "rr_vs_overlap.png"),
        ("moved", "n_moved", "objects moved between the captures", "rr_vs_moved.png"),
    ):
        points = _axis_values(report, axis, key)
        if not points:
            continue
        fig, ax = plt.subplots(figsize=(4.8, 3.2), dpi=100)
        for k, m in enumerate(report["summary_all"]):  # shrinking markers keep coinciding points visible
            ax.plot(
                [v for v, _ in points],
                [report["summary"][lv][m]["RR"] * 100 for _, lv in points],
                marker="osD^v"[k % 5],
                markersize=9 - 1.5 * k,
                linewidth=2.2 - 0.4 * k,
                label=m,
            )
        ax.set(xlabel=xlabel, ylabel="registration recall (%)", ylim=(-5, 105))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / name)
        plt.close(fig)
        written.append(out / name)
    return written
