"""Reporting: results files (atomic writes), markdown tables, plots, and aggregation over
seeds. One place for every entry point, one plotting convention (:mod:`.plots`)."""
