"""The run record ``run.mcap``: its channels and schemas, the recorder that writes it, the reader
that loads it back, Foxglove's scene (docs/ARCHITECTURE.md, "Records and reports")."""
