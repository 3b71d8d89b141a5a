"""``meshguard figures --out DIR``: the report's figures as PNGs, with their numbers.

The data and the numbers come from :mod:`meshguard.services.report_figures`; this module only draws
them with matplotlib (Agg backend, no display needed) and writes ``DIR/fig-<id>.png``,
``DIR/results.json`` (every figure's numbers beside the report's statements) and
``DIR/README.md`` (the same as tables).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import textwrap
from pathlib import Path
from typing import Any

DESCRIPTION = """\
Regenerate the figures of Chen & Brennan's report from MeshGuard's own model: 2.3 (peak-to-peak
response against NΛ), 3.2 (the three actuator forces), 6.1a-f (healthy gear), 6.2a-f (cracked
tooth), 6.3a-b (Dalpiaz-Meneghetti stiffness) and 6.4a-d (two-harmonic stiffness). Writes one
PNG per figure, results.json (each figure's key numbers: mesh-order amplitudes, attenuation in
dB, force ratio, fault angle, natural frequency in orders, next to what the report states) and
README.md (the same as tables, with the reasons where they differ)."""


def register(sub: Any) -> None:
    """Add the ``figures`` subcommand to an ``argparse`` subparsers object."""
    p = sub.add_parser("figures", help="regenerate the report's figures as PNGs + numbers",
                       description=DESCRIPTION,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, metavar="DIR",
                   help="output directory (created if missing)")
    p.add_argument("--quick", action="store_true",
                   help="shorter simulations and a coarser fig. 2.3 sweep (seconds, for tests)")
    p.add_argument("--dpi", type=int, default=110, help="PNG resolution (110)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"meshguard figures: error: --out {out}: exists and is not a directory",
              file=sys.stderr)
        return 2
    if not 20 <= args.dpi <= 600:
        print(f"meshguard figures: error: --dpi {args.dpi}: must be in [20, 600]",
              file=sys.stderr)
        return 2
    import matplotlib

    matplotlib.use("Agg")
    from tqdm import tqdm

    from meshguard.services.report_figures import all_figures

    try:
        out.mkdir(parents=True, exist_ok=True)
        entries = []
        groups = all_figures(quick=args.quick)
        with tqdm(groups, desc="figures", unit="group", file=sys.stderr) as bar:
            for name, compute in bar:
                bar.set_postfix_str(name)
                for figure in compute():
                    png = f"fig-{figure.id}.png"
                    _render(figure, out / png, dpi=args.dpi)
                    entries.append(_entry(figure, png))
        results = {"source": "Chen & Brennan, active control and condition monitoring of "
                             "gear vibration; MeshGuard services/report_figures.py",
                   "quick": bool(args.quick), "figures": entries}
        (out / "results.json").write_text(json.dumps(results, indent=1, ensure_ascii=False))
        (out / "README.md").write_text(_readme(entries))
    except OSError as exc:
        print(f"meshguard figures: error: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {len(entries)} figures, results.json and README.md to {out}")
    return 0


def _finite(value: float | None) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def _entry(figure: Any, png: str) -> dict[str, Any]:
    return {"id": figure.id, "caption": figure.caption, "png": png,
            "numbers": [{"name": n.name, "value": _finite(n.value), "unit": n.unit,
                         "report": n.report, "expected": _finite(n.expected), "note": n.note}
                        for n in figure.numbers]}


def _render(figure: Any, path: Path, *, dpi: int) -> None:
    import matplotlib.pyplot as plt

    panels = figure.panels
    title = textwrap.wrap(f"Fig. {figure.id}: {figure.caption}", 90)
    height = 3.1 * len(panels) + 0.2 * len(title) + 0.3  # inches
    fig, axes = plt.subplots(len(panels), 1, figsize=(8.0, height), squeeze=False)
    for ax, panel in zip(axes[:, 0], panels, strict=True):
        _draw(fig, ax, panel)
    fig.suptitle("\n".join(title), fontsize=10)
    # fixed margins (inches): tight_layout would measure every tick label, twice the cost
    fig.subplots_adjust(left=0.1, right=0.97, bottom=0.55 / height,
                        top=1 - (0.45 + 0.2 * len(title)) / height, hspace=0.75 / 3.1 * 1.4)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def _draw(fig: Any, ax: Any, panel: Any) -> None:
    import numpy as np

    if panel.kind == "image":
        mesh = ax.imshow(panel.image, origin="lower", aspect="auto", cmap="magma",
                         extent=(*panel.x_edges, *panel.y_edges), interpolation="nearest")
        fig.colorbar(mesh, ax=ax, label="dB re max", pad=0.01)
    elif panel.kind == "spectrum":
        for s in panel.series:
            peak = float(np.max(s.y)) if s.y.size else 1.0
            floor = max(peak * 1e-4, 1e-300)
            y = np.maximum(s.y, floor)
            ax.vlines(s.x, floor, y, linewidth=1.2)
            ax.set_yscale("log")
            ax.set_ylim(floor, peak * 3 if peak > 0 else 1.0)
            ax.set_xlim(s.x[0] - 1, s.x[-1] + 1)
    else:
        for s in panel.series:
            dashed = s.label == "P0"
            ax.plot(s.x, s.y, label=s.label or None, linewidth=0.8 if dashed else 1.0,
                    linestyle="--" if dashed else "-", color="0.5" if dashed else None)
        if any(s.label for s in panel.series):
            ax.legend(fontsize=8, loc="best", ncol=2, framealpha=0.8)
        if panel.log_y:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    colour = "cyan" if panel.kind == "image" else "tab:red"
    for x in panel.marks:
        ax.axvline(x, color=colour, linestyle="--", linewidth=1.0)
    if panel.marks and panel.mark_label:
        ax.annotate(f" {panel.mark_label} ", (panel.marks[0], 0.97), xycoords=("data",
                    "axes fraction"), color=colour, ha="right", va="top", fontsize=8)
    if panel.xlabel.startswith("shaft angle"):
        ax.set_xticks(np.arange(0, 361, 45))
        ax.set_xlim(0, 360)
    ax.set_title(panel.title, fontsize=9)
    ax.set_xlabel(panel.xlabel)
    ax.set_ylabel(panel.ylabel)


def _fmt(value: float | None, unit: str = "") -> str:
    if value is None:
        return "–"
    text = f"{value:.4g}"
    return f"{text} {unit}".strip()


def _readme(entries: list[dict[str, Any]]) -> str:
    lines = [
        "# The report's figures, regenerated",
        "",
        "Made by `meshguard figures` from MeshGuard's model (`services/report_figures.py`). "
        "For each figure: the numbers it shows, what the report states, the closed form "
        "or the report's value where there is one, and why they differ.",
        "",
    ]
    for e in entries:
        lines += [f"## Fig. {e['id']}", "", e["caption"], "", f"![Fig. {e['id']}]({e['png']})",
                  ""]
        if not e["numbers"]:
            continue
        lines += ["| quantity | MeshGuard | report | expected | note |",
                  "|---|---|---|---|---|"]
        for n in e["numbers"]:
            cells = [n["name"], _fmt(n["value"], n["unit"]), n["report"],
                     _fmt(n["expected"], n["unit"]), n["note"]]
            lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
        lines.append("")
    return "\n".join(lines)
