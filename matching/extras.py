"""fieldloc's optional extras (pyproject.toml's optional-dependencies): the module each one provides, and the
one-line error, naming the extra to install, when a command needs a module that is not installed."""

import importlib
from types import ModuleType

from fieldloc.matching.codes import Code
from fieldloc.matching.errors import FieldlocError


def _install(extra: str) -> str:
    return f"pip install 'fieldloc[{extra}]' (in a checkout: .venv/bin/pip install '.[{extra}]')"


# module -> (code, message) of the error that says which extra brings it
MISSING = {
    "rerun": (Code.VIEW_NOT_INSTALLED, f"the view needs rerun-sdk: {_install('view')}"),
    "cryptography": (Code.CRYPTOGRAPHY_MISSING, "fieldloc certs needs the cryptography package: "
                                             "pip install 'fieldloc[security]'"),
    "hypothesis": (Code.HYPOTHESIS_MISSING, f"fieldloc bench-reliability needs hypothesis (the test extra): "
                                         f"{_install('test')}"),
}


def require(module: str) -> ModuleType:
    """The optional `module` (a key of MISSING), imported; FieldlocError naming its extra when it is missing."""
    try:
        return importlib.import_module(module)
    except ImportError:
        code, message = MISSING[module]
        raise FieldlocError(code, message) from None
