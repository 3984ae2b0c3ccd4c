"""Helpers shared by the benchmark scripts: the package's timer (volsplat_cl.bench.time_stats)
and markdown tables."""
from __future__ import annotations

from typing import Dict, List, Sequence

from volsplat_cl.bench import time_stats  # noqa: F401  (re-exported for the scripts)


def markdown_table(rows: Sequence[Dict[str, object]], columns: Sequence[str]) -> str:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1e-2 or abs(v) >= 1e4 else f"{v:.2f}"
        return str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        lines.append("| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |")
    return "\n".join(lines)


def rows_to_markdown(rows: List[Dict[str, object]]) -> str:
    columns: List[str] = []
    for r in rows:
        for k in r:
            if k not in columns:
                columns.append(k)
    return markdown_table(rows, columns)
