"""The matching benchmark (``gangue bench``): the seed's datasets, metrics and tables on simulated pairs.

simulator.datasets makes the pairs; methods names the locator backends and settings compared (presets and
command-line variants); runner runs them like the service; metrics holds the definitions (pure functions);
report writes tables, JSON and PNGs; saved writes and reads runs (JSON) for re-rendering, merging and
resuming; compare sets two saved runs side by side level by level.
"""
