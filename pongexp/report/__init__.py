"""The report: test games, statistics tables, figures, files."""
