"""Locators: find the recognised target in the sorting image (one backend per matching method)."""

from appliance.locator.backends import open_locator, registry
from appliance.locator.base import Locator
from appliance.locator.types import Box, LocateResult, MatchSet, PreparedTarget

__all__ = ["Box", "LocateResult", "Locator", "MatchSet", "PreparedTarget", "open_locator", "registry"]
