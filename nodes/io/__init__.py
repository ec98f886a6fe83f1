"""The ``io`` node family."""
