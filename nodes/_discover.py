"""Registration shared by the built-in families: every module named ``nodes*.py`` in a family's
package is imported and each :class:`Node` subclass defined there is registered.

A family can then grow by adding a module, without editing a shared list. A module that fails
to import is reported (through the registry) and the family's other modules still register.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil

from facegraph.runtime import Node


def register_family(registry, package_name):
    package = importlib.import_module(package_name)
    for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda m: m.name):
        if not info.name.startswith("nodes"):
            continue
        module_name = f"{package_name}.{info.name}"
        try:
            module = importlib.import_module(module_name)
        except Exception as exc:
            registry.report_problem(module_name, exc)
            continue
        for _, obj in inspect.getmembers(module, inspect.isclass):
            if (issubclass(obj, Node) and obj.__module__ == module_name
                    and getattr(obj, "type_name", "")):
                try:
                    registry.add(obj)
                except Exception as exc:
                    registry.report_problem(f"{module_name}.{obj.__name__}", exc)
