"""The ``text`` node family."""
