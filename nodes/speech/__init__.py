"""The ``speech`` node family."""
