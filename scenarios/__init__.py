"""The scenarios safeform ships, as a data package.

Installed as ``safeform_scenarios`` (``setup.py`` maps this directory to that name), so the
TOML files here are package data of every installation; ``protocol.scenario_catalog`` finds
them by name. Nothing here is code.
"""
