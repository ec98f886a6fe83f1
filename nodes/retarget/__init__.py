"""The ``retarget`` node family."""
