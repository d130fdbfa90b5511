"""What a run means: its summary, per-step series and exports, the report and its figures, and
the number formatting every table shares (docs/ARCHITECTURE.md, "Records and reports")."""
