"""PROSE: training-free registration of two indoor captures through object-level scene graphs."""

__version__ = "0.1.0"
