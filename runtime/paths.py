"""Where things are: the project root, the data root, the cache."""

from __future__ import annotations

import os
from pathlib import Path

from .errors import InputError

_HERE = Path(__file__).resolve().parent


def project_root() -> Path:
    """The source checkout (the folder holding ``pyproject.toml`` and ``runtime/``) when facegraph
    runs from one (an editable install), otherwise the working directory."""
    root = _HERE.parent
    if (root / "pyproject.toml").exists() and (root / "runtime").is_dir():
        return root
    return Path.cwd()


def data_root(override=None) -> Path:
    """The sample-data root: ``override`` (``--data``), else ``$FACEGRAPH_DATA``, else
    ``../shared/data`` from the project root."""
    if override:
        return Path(override).expanduser().resolve()
    env = os.environ.get("FACEGRAPH_DATA")
    if env:
        return Path(env).expanduser().resolve()
    return (project_root() / ".." / "shared" / "data").resolve()


def cache_root(override=None) -> Path:
    """The one on-disk cache (node outputs and ``ctx.memo`` values): ``override`` (``--cache``),
    else ``$FACEGRAPH_CACHE``, else the user's cache folder as pip and other tools use it:
    ``$XDG_CACHE_HOME/facegraph`` (when that is an absolute path), else
    ``~/.cache/facegraph``. Never inside the source checkout or an installed package."""
    if override:
        return Path(override).expanduser().resolve()
    env = os.environ.get("FACEGRAPH_CACHE")
    if env:
        return Path(env).expanduser().resolve()
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    base = Path(xdg) if xdg and Path(xdg).is_absolute() else Path.home() / ".cache"
    return base / "facegraph"


def resolve_input_path(value: str, base_dir=None, data=None) -> Path:
    """An input path as graphs write it: ``data:grid_s1/video/x.mpg`` is under the data root; a
    relative path is under ``base_dir`` (the graph file's folder; the working directory for
    values given on the command line); ``~`` is expanded."""
    if value.startswith("data:"):
        return data_path(value[len("data:"):], data)
    p = Path(value).expanduser()
    if p.is_absolute():
        return p
    return (Path(base_dir) if base_dir else Path.cwd()) / p


def data_path(relative: str, data=None) -> Path:
    """``relative`` under the data root, refused (InputError naming the root) when it leaves it.

    The check is on the path as written (``..`` segments folded), not on where symlinks inside
    the root point: a data root may well be a tree of links to elsewhere, but a graph file must
    not reach ``data:../../etc/hostname``.
    """
    root = data_root(data)
    full = Path(os.path.normpath(root / relative.lstrip("/")))
    if full != root and root not in full.parents:
        raise InputError(f"data:{relative} leaves the data root {root}; data: paths must stay "
                         "inside it (--data DIR or FACEGRAPH_DATA moves the root)")
    return full
