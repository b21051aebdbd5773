"""gapperc.dataset (see ARCHITECTURE.md)."""
