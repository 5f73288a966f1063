"""The locator backends by name (``locator.backend``) and opening the configured one."""

from __future__ import annotations

from appliance.base.registry import BackendRegistry
from appliance.locator.base import Locator
from appliance.locator.settings import LocatorSettings

registry: BackendRegistry[Locator] = BackendRegistry(
    "locator",
    {
        "classical": "appliance.locator.classical:ClassicalLocator",
        "imssp": "appliance.locator.imssp:ImsspLocator",
        "superpoint+superglue": "appliance.locator.imssp:SuperPointSuperGlueLocator",
    },
)


def open_locator(settings: LocatorSettings) -> Locator:
    """The backend that ``settings.backend`` names, opened with ``settings``."""
    return registry.load(settings.backend)(settings)
