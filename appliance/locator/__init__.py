"""Locators: find the recognised target in the sorting image (one backend per matching method)."""

from appliance.locator.base import LocateResult, Locator, MatchSet, PreparedTarget, open_locator, registry

__all__ = ["LocateResult", "Locator", "MatchSet", "PreparedTarget", "open_locator", "registry"]
