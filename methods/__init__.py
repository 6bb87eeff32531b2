"""Registry of online methods, keyed by the name used in configs (`method.name`).

The key equals the file name and the class's `name`; configs/default.yaml has one `methods.<name>` block
for each. Order is the paper's Table II order (source_only first, for Fig. 3), then the joint upper bound.

REFERENCE_ROWS are the other valid `method.name` values: training-free place recognizers with no network and
no online learning (Scan Context, models/scan_context.py), so no Method class; run_ocl.py evaluates each
environment once and fills every row of the F1 matrix with it, and tables.py shows them above the methods.
"""
from methods.agem import AGEM
from methods.base import Method
from methods.er import ER
from methods.ewcpp import EWCpp
from methods.finetune import FineTune
from methods.incloud import InCloud
from methods.joint import Joint
from methods.lwf import LwF
from methods.oclplace import OCLPlace
from methods.source_only import SourceOnly
from utils.config import ConfigError

METHODS: dict[str, type[Method]] = {m.name: m for m in (SourceOnly, FineTune, LwF, EWCpp, AGEM, ER, InCloud,
                                                        OCLPlace, Joint)}

REFERENCE_ROWS = ('scan_context',)


def get_method(name: str) -> type[Method]:
    """The class registered as `name`; ConfigError (a ValueError) listing the valid names otherwise."""
    if name not in METHODS:
        raise ConfigError(f'key method.name: unknown method {name!r} (valid: {", ".join(METHODS)}; '
                          f'training-free reference rows: {", ".join(REFERENCE_ROWS)})')
    return METHODS[name]
