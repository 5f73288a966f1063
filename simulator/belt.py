"""Simulated conveyor: belt travel with speed fluctuation, and the wrapping encoder on it."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class BeltProfile:
    speed_mm_s: float = 400.0
    # (relative amplitude, period s, phase rad): slow drift plus a faster wobble of the drive.
    fluctuation: tuple[tuple[float, float, float], ...] = ((0.12, 6.0, 0.0), (0.04, 1.3, 1.0))
    counts_per_mm: float = 20.0
    encoder_bits: int = 32
    # Starts close to the top of the counter so every demo crosses the wrap a few seconds in.
    encoder_start: int = (1 << 32) - 20 * 400 * 6


class SimBelt:
    """Belt position is analytic in time, so any thread can ask for it at any instant."""

    def __init__(self, profile: BeltProfile, t0: float) -> None:
        self.profile = profile
        self.t0 = t0
        self.modulus = 1 << profile.encoder_bits

    def speed_mm_s(self, t: float) -> float:
        s = self.profile.speed_mm_s
        tau = t - self.t0
        return s * (1.0 + sum(a * math.sin(2 * math.pi * tau / p + ph) for a, p, ph in self.profile.fluctuation))

    def position_mm(self, t: float) -> float:
        """Belt travel since t0 (the integral of ``speed_mm_s``); negative before t0."""
        s = self.profile.speed_mm_s
        tau = t - self.t0
        wobble = sum(
            a * p / (2 * math.pi) * (math.cos(ph) - math.cos(2 * math.pi * tau / p + ph))
            for a, p, ph in self.profile.fluctuation
        )
        return s * (tau + wobble)

    def unwrapped_count(self, t: float) -> int:
        return self._unwrapped_at_travel(self.position_mm(t))

    def encoder_count(self, t: float) -> int:
        return self.count_at_travel(self.position_mm(t))

    def count_at_travel(self, travel_mm: float) -> int:
        """What the encoder shows when the belt has travelled ``travel_mm``."""
        return self._unwrapped_at_travel(travel_mm) % self.modulus

    def _unwrapped_at_travel(self, travel_mm: float) -> int:
        return self.profile.encoder_start + math.floor(travel_mm * self.profile.counts_per_mm)

    def position_at_count(self, raw: int, near_t: float) -> float:
        """Belt travel at which the encoder showed ``raw``; ``near_t`` resolves the wrap."""
        ref = self.unwrapped_count(near_t)
        d = (raw - ref) % self.modulus
        if d >= self.modulus // 2:
            d -= self.modulus
        # +0.5: the counter shows n for the whole interval [n, n+1) counts.
        return (ref + d - self.profile.encoder_start + 0.5) / self.profile.counts_per_mm
