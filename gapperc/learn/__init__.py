"""gapperc.learn (see ARCHITECTURE.md)."""
