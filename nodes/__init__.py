"""The built-in node families. Each sub-package holds its numerical code as plain functions and
classes, plus a ``plugin`` module that registers its nodes through the same entry-point hook a
third-party plugin uses."""
