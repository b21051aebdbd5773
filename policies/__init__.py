"""The committed models, shipped as ``gapperc.models``: ``index.toml`` (the registry, read by
``gapperc.learn.registry``) and the recommended checkpoints with their cards."""
