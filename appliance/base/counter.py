"""Encoder counter arithmetic: counters wrap (24/32-bit), and a step across the wrap is a small step."""

from __future__ import annotations


def wrap_delta(new: int, old: int, bits: int = 32) -> int:
    """Signed shortest difference ``new - old`` of two wrapping counter values."""
    mod = 1 << bits
    d = (new - old) % mod
    return d - mod if d >= mod // 2 else d
