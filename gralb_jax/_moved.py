"""Old import paths of modules that moved: each old module warns once and re-exports the new ones."""

from __future__ import annotations

import importlib
import warnings


def reexport(old: str, namespace: dict, moves: dict[str, str]) -> None:
    """Fill module `old`'s namespace with moves {name: "new.module:new_name"} and warn (DeprecationWarning, at
    the importer's line) that it moved."""
    for name, target in moves.items():
        module, _, attr = target.partition(":")
        namespace[name] = getattr(importlib.import_module(module), attr or name)
    where = sorted({t.partition(":")[0] for t in moves.values()})
    warnings.warn(f"{old} moved to {', '.join(where)}; import from there (the old path will go)",
                  DeprecationWarning, stacklevel=3)
    namespace["__all__"] = sorted(moves)
