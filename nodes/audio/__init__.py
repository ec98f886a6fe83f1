"""The ``audio`` node family."""
