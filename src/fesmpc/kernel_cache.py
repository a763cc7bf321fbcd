"""Which numba kernels were compiled (rather than loaded from the on-disk cache) in this process."""

from __future__ import annotations

import sys

__all__ = ["compiled_this_run"]


def compiled_this_run() -> list[str]:
    """Names of the fesmpc kernels whose machine code was compiled, not loaded from cache, in this process."""
    try:
        from numba.core.registry import CPUDispatcher
    except ImportError:  # pragma: no cover
        return []
    names = []
    for mod_name, mod in list(sys.modules.items()):
        if mod is None or not (mod_name.startswith("fesmpc") or mod_name.startswith("fesmpc_")):
            continue
        for attr, obj in list(vars(mod).items()):
            if isinstance(obj, CPUDispatcher) and getattr(obj, "__module__", None) == mod_name:
                if sum(obj.stats.cache_misses.values()) > 0:
                    names.append(f"{mod_name}.{attr}")
    return sorted(set(names))
