"""An example facegraph plugin package (see README.md)."""
