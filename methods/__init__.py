"""Registry of online methods, keyed by the name used in configs (`method.name`).

The key equals the file name and the class's `name`; configs/default.yaml has one `methods.<name>` block
for each. Order is the paper's Table II order (source_only first, for Fig. 3).
"""
from methods.base import Method
from methods.source_only import SourceOnly

METHODS: dict[str, type[Method]] = {m.name: m for m in (SourceOnly,)}


def get_method(name: str) -> type[Method]:
    if name not in METHODS:
        raise KeyError(f'unknown method.name {name!r}; valid: {", ".join(METHODS)}')
    return METHODS[name]
