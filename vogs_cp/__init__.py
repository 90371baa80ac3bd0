"""vogs-cp: a multi-process V2V simulator for vision-only collaborative semantic occupancy."""

__version__ = "0.1.0"
