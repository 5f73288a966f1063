"""Benchmark methods by name: a locator backend plus settings overrides.

A preset is one line below. Every backend in ``appliance.locator.registry`` that no preset uses joins the
benchmark under its backend name with default settings, so a backend registered later is benchmarked at once.
A variant (``gangue bench --variant NAME=JSON``) is a method made on the command line: a name and the
``locator`` sections it overrides, on the imssp backend unless it names another (``"backend": "classical"``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from appliance.base.settings import build
from appliance.locator import registry
from appliance.locator.settings import LocatorSettings
from appliance.models import MATCHER_DEPTHS, MATCHER_NAME, depth_name, finetuned_name


@dataclass(frozen=True)
class Method:
    name: str
    backend: str
    description: str
    overrides: Mapping[str, Any] = field(default_factory=dict)  # LocatorSettings sections, e.g. {"geometry": {...}}

    def settings(self) -> LocatorSettings:
        """The locator settings, validated like a configuration file (unknown keys and bad values refused)."""
        return build(LocatorSettings, {**self.overrides, "backend": self.backend}, file=f"bench method {self.name}")


def _preset(name: str, backend: str, description: str, **sections: Mapping[str, Any]) -> Method:
    return Method(name, backend, description, dict(sections))


def _classical(detector: str, method: str) -> Method:
    return _preset(
        f"{detector}-{method}",
        "classical",
        f"{detector.upper()} + ratio test + {method.upper()}",
        classical={"detector": detector},
        geometry={"method": method},
    )


PRESETS: dict[str, Method] = {
    m.name: m
    for m in (
        *(_classical(d, g) for d in ("orb", "akaze", "sift") for g in ("ransac", "prosac")),
        # IMSSP and the seed's ablations: without the improved MSRCR, RANSAC instead of PROSAC, and Eq. 4 as
        # written (beta not floored).
        _preset(
            "imssp",
            "imssp",
            "improved MSRCR + XFeat + LighterGlue (fine-tuned 4 layers, published 6 where weakly supported) + PROSAC, "
            "SIFT where the networks find nothing (default)",
        ),
        _preset(
            "imssp-nosecond",
            "imssp",
            "IMSSP without the SIFT second opinion: the networks alone",
            imssp={"second_opinion": ""},
        ),
        _preset("imssp-nomsrcr", "imssp", "IMSSP without the improved MSRCR", imssp={"enhance": False}),
        _preset("imssp-ransac", "imssp", "IMSSP with RANSAC instead of PROSAC", geometry={"method": "ransac"}),
        _preset("imssp-eq4", "imssp", "IMSSP, Eq. 4 as written (beta_floor 0)", imssp={"msrcr": {"beta_floor": 0.0}}),
        # Matchers compared: the published LighterGlue alone, all 6 layers, and stopped after 4 / 3 of its 6
        # layers (its own trained heads there): the speed it buys. These rows have no second opinion, so that
        # the found rates compare the networks, not SIFT.
        _preset(
            "imssp-lighterglue",
            "imssp",
            "IMSSP with the published LighterGlue alone, all 6 layers",
            imssp={"onnx": {"matcher": MATCHER_NAME, "fallback_matcher": ""}, "second_opinion": ""},
        ),
        *(
            _preset(
                f"imssp-d{d}",
                "imssp",
                f"IMSSP with LighterGlue stopped after layer {d} of 6",
                imssp={"onnx": {"matcher": depth_name(d), "fallback_matcher": ""}, "second_opinion": ""},
            )
            for d in MATCHER_DEPTHS
        ),
        _preset(
            "imssp-cascade",
            "imssp",
            "IMSSP with LighterGlue stopped after layer 4, all 6 layers where its matches are weakly supported",
            imssp={"onnx": {"matcher": depth_name(4), "fallback_matcher": MATCHER_NAME}, "second_opinion": ""},
        ),
        # The default's first matcher alone: LighterGlue stopped after layer 4 and fine-tuned here
        # (gangue models finetune), no fallback.
        _preset(
            "imssp-belt-d4",
            "imssp",
            "IMSSP with LighterGlue stopped after layer 4, fine-tuned here, no fallback",
            imssp={"onnx": {"matcher": finetuned_name(4), "fallback_matcher": ""}, "second_opinion": ""},
        ),
        # The seed's own networks, with weights trained in this project (gangue train).
        _preset(
            "superpoint+superglue",
            "superpoint+superglue",
            "improved MSRCR + SuperPoint + SuperGlue (trained here) + PROSAC",
        ),
    )
}


def available_methods() -> dict[str, Method]:
    """Presets, then every registered backend without a preset (by backend name, default settings)."""
    methods = dict(PRESETS)
    with_preset = {m.backend for m in PRESETS.values()}
    for backend in registry.names():
        if backend not in with_preset and backend not in methods:
            methods[backend] = Method(backend, backend, f"{backend} locator backend, default settings")
    return methods


def get_method(name: str) -> Method:
    methods = available_methods()
    try:
        return methods[name]
    except KeyError:
        raise KeyError(f"unknown bench method {name!r}; valid methods: {', '.join(methods)}") from None


def resolve_methods(names: Sequence[str] | None) -> list[Method]:
    """Methods by name in the order given (commas split too); None or empty: all available methods."""
    if not names:
        return list(available_methods().values())
    flat = [n.strip() for item in names for n in item.split(",") if n.strip()]
    out: list[Method] = []
    for n in flat:
        m = get_method(n)
        if m not in out:
            out.append(m)
    return out


def parse_variant(text: str) -> Method:
    """``NAME=JSON``: a method of that name with those locator settings overrides (validated when it opens)."""
    name, sep, overrides = text.partition("=")
    name = name.strip()
    if not sep or not name:
        raise ValueError(f"variant {text!r}: expected NAME=JSON")
    try:
        sections = json.loads(overrides)
    except json.JSONDecodeError as exc:
        raise ValueError(f"variant {name}: bad JSON: {exc}") from None
    if not isinstance(sections, dict):
        raise ValueError(f"variant {name}: the overrides must be a JSON object")
    backend = sections.pop("backend", "imssp")
    if not isinstance(backend, str):
        raise ValueError(f"variant {name}: backend must be a string")
    return Method(name, backend, f"variant {name}", sections)
