"""The ``render`` node family."""
