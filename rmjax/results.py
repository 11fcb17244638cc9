"""The public results API, ``rmjax.results.load``; implemented in rmjax/report/results.py."""

from rmjax.report.results import ID_COLUMNS, INPUT_COLUMNS, load

__all__ = ["ID_COLUMNS", "INPUT_COLUMNS", "load"]
