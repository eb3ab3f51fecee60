"""The project's native modules: compiled when it is installed (setup.py), loaded here.

`require(name, what)` imports the extension module `name`, checks that it was built from the sources
in this tree, and returns it. It raises `NativeUnavailable`, naming the module, what needs it and how
to build it, where the module was not built (an install without a C compiler or Python's headers, a
source tree never installed), and `NativeStale` (a NativeUnavailable) where it was built from other
sources than those beside it: an editable install whose C file or header changed after the build
would otherwise run the old code without a word. Services call it when they start, so a service
whose native part is missing or stale refuses to start instead of running something else.

The check: setup.py compiles each module with the SHA-256 of its sources (`source_digest`: the C file
and every header or C file it includes, `SOURCES`) as `SOURCE_SHA256`; here the same digest is taken
of the files in the tree and the two are compared, once per module and process. Where those files
are absent (an install that did not copy the C files) there is nothing to compare. setup.py
loads this file by its path for `source_digest`, so the build and the check share one definition.

Nothing here compiles anything; this file imports nothing from the project.
"""

from __future__ import annotations

import hashlib
import importlib
from pathlib import Path
from types import ModuleType
from typing import Iterable

__all__ = ["NativeStale", "NativeUnavailable", "require", "source_digest", "stale_reason"]

BUILD_HINT = "build it by installing the project (bash scripts/setup.sh, which needs a C compiler and Python's headers)"
REBUILD_HINT = "rebuild it by reinstalling the project (bash scripts/setup.sh, or .venv/bin/python -m pip install -e .)"

_verified: dict[str, ModuleType] = {}


class NativeUnavailable(RuntimeError):
    """A native module is missing or does not fit this Python side; the message says which and why."""


class NativeStale(NativeUnavailable):
    """A native module was built from other sources than those in the tree; the message says which."""


def source_digest(root: Path, sources: Iterable[str]) -> str:
    """SHA-256 (hex) of the files `sources` (paths relative to `root`, '/'-separated), in that order: each
    file's path, its length and its bytes, so that moving bytes between files changes it too."""
    h = hashlib.sha256()
    for rel in sources:
        data = (Path(root) / rel).read_bytes()
        h.update(f"{rel}\0{len(data)}\0".encode())
        h.update(data)
    return h.hexdigest()


def _root(module: ModuleType) -> Path:
    """The folder the module's dotted name starts in (services.planner._native: two folders above its file)."""
    return Path(module.__file__).resolve().parents[module.__name__.count(".")]


def stale_reason(module: ModuleType) -> str | None:
    """Why the built `module` does not match its sources in the tree (a sentence), or None where it does or
    where its sources are not there to compare."""
    built = getattr(module, "SOURCE_SHA256", None)
    sources = getattr(module, "SOURCES", None)
    if not isinstance(built, str) or not isinstance(sources, str):
        return "it was built without the digest of its sources (not by this project's setup.py)"
    files = sources.split(":")
    root = _root(module)
    if not all((root / f).is_file() for f in files):
        return None
    if source_digest(root, files) != built:
        return f"its sources changed after it was built ({', '.join(files)})"
    return None


def require(name: str, what: str) -> ModuleType:
    """The extension module `name` (e.g. "services.planner._native"), needed by `what`, checked against its
    sources; NativeUnavailable when it cannot be imported, NativeStale when it was built from other sources."""
    try:
        module = importlib.import_module(name)
    except ImportError as e:
        raise NativeUnavailable(f"{what} needs the native module {name}, which is not built here ({e}); "
                                f"{BUILD_HINT}") from None
    if _verified.get(name) is module:
        return module
    reason = stale_reason(module)
    if reason is not None:
        raise NativeStale(f"{what} needs the native module {name}, which is stale: {reason}; {REBUILD_HINT}")
    _verified[name] = module
    return module
