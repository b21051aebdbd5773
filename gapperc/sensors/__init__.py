"""gapperc.sensors (see ARCHITECTURE.md)."""
