"""The project's native modules: compiled when it is installed (setup.py), imported here.

`require(name, what)` imports the extension module `name` and returns it; where it was not built (an
install without a C compiler or Python's headers, a source tree never installed) it raises
`NativeUnavailable`, naming the module, what needs it and how to build it. Services call it when
they start, so a service whose native part is missing refuses to start instead of running slower.
Nothing here compiles anything.
"""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["NativeUnavailable", "require"]

BUILD_HINT = "build it by installing the project (bash scripts/setup.sh, which needs a C compiler and Python's headers)"


class NativeUnavailable(RuntimeError):
    """A native module is missing or does not fit this Python side; the message says which and why."""


def require(name: str, what: str) -> ModuleType:
    """The extension module `name` (e.g. "services.runtime._awake"), needed by `what`; NativeUnavailable
    when it cannot be imported."""
    try:
        return importlib.import_module(name)
    except ImportError as e:
        raise NativeUnavailable(f"{what} needs the native module {name}, which is not built here ({e}); "
                                f"{BUILD_HINT}") from None

