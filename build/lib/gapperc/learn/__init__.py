"""Learning: the selector network, offline training and checkpoints."""
