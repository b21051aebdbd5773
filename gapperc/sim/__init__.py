"""gapperc.sim (see ARCHITECTURE.md)."""
