"""Reports from saved results only: tables, figures, ``report.md``."""

from .report import make_report, tables_from_runs

__all__ = ["make_report", "tables_from_runs"]
