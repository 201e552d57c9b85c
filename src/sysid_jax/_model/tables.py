"""Plain-text tables, standard library only: how results print (`print(fit)`) and what the
command line shows."""

from __future__ import annotations


def table(headers: list[str], rows: list[list[str]]) -> str:
    """A plain-text table, columns left-aligned."""
    widths = [max([len(h), *(len(r[i]) for r in rows)]) for i, h in enumerate(headers)]
    line = lambda cells: "  ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)).rstrip()  # noqa: E731
    return "\n".join([line(headers), line(["-" * w for w in widths]), *map(line, rows)])


__all__ = ["table"]
