"""gapperc: occupancy-map perception and datasets for robots that must pass narrow gaps."""
import os

# Idle OpenMP threads sleep rather than spin: the trainer's learner waits on worker processes that
# step the environments, and a spinning torch thread takes the core one of them needs (training
# with 2 workers on 2 cores ran about a fifth slower). The same thread count, the same numbers.
# It takes effect only if set before torch is first imported; a value the user set is kept.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
