"""The pluggy markers, named once. Plugins use ``from facegraph.runtime import hookimpl``."""

import pluggy

PROJECT = "facegraph"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)
