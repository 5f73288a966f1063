"""Gangue sorter vision appliance: recognition source -> tracker -> camera -> locator -> belt -> PLC.

Importing this package is cheap and imports no driver SDK; backends load lazily by name.
"""

__version__ = "0.1.0"
