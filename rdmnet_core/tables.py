"""The one number formatter and the one Markdown table builder of every table this package prints or writes
(``rdmnet compare`` / ``batch`` / ``evaluate``, the scaling sweeps, ``rdmnet report``'s generated docs blocks)."""
from __future__ import annotations

import math
import numbers
from typing import Any, Iterable, List, Sequence

__all__ = ["fmt", "md_table", "text_table"]


def fmt(value: Any, spec: str = ".2f", missing: str = "-") -> str:
    """``value`` by the format ``spec``; ``missing`` for None and for a non-finite number (NaN / inf: a metric that
    is not defined, e.g. RRE over zero successful pairs), so a table never shows 'nan'."""
    if value is None or (isinstance(value, numbers.Real) and not math.isfinite(value)):
        return missing
    return format(value, spec)


def md_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> List[str]:
    """The lines of a GitHub Markdown table (cells as given: a caller escapes '|' in free text it puts there)."""
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + \
        ["| " + " | ".join(r) + " |" for r in rows]


def text_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A plain-text table for the terminal: columns left-aligned to their widest cell, two spaces apart."""
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    line = "  ".join(f"{{:<{w}}}" for w in widths)
    return "\n".join([line.format(*header)] + [line.format(*r) for r in rows]) + "\n"
