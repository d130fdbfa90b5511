"""A live run: launching and supervising its processes, watching what it publishes, the run
registry and ``safeform cmd`` (docs/ARCHITECTURE.md, "Layers")."""
