"""gapperc.bags (see ARCHITECTURE.md)."""
