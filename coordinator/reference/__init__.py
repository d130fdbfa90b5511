"""The yardsticks: the centralized QP and the half split, the whole system in one process, and
an in-memory run recorded like a real one (docs/ARCHITECTURE.md, "One step")."""
