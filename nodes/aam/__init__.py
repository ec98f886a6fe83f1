"""The ``aam`` node family."""
