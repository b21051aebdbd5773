"""Evaluation: tables, reports, pictures and the demo."""
