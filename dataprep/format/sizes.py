"""Byte counts as people read them (the report, the memory budget's refusals)."""
from __future__ import annotations


def format_bytes(n: int | float) -> str:
    """1536 -> '1.5 KiB', 7.2 * 2**30 -> '7.2 GiB'."""
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError("unreachable")
