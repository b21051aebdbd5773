"""The commands: one module per stage, each command an args dataclass (its options, defaults and
help, read by :mod:`gapperc.options`) and one function that runs it, prints what it did and shows
progress. Only :mod:`gapperc.cli` imports this package."""
