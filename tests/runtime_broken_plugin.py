"""A plugin module that raises at import (tests: a broken plugin is reported and skipped)."""

raise RuntimeError("this plugin is broken on purpose")
