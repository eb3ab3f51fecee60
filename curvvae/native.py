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


# -- transitional: run-time compilation, removed once every C file is an installed module ------------

import ctypes  # noqa: E402
import hashlib  # noqa: E402
import os  # noqa: E402
import platform  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
from collections.abc import Callable, Mapping  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402


def cache_dir() -> Path:
    return Path(os.environ.get("CURVVAE_CACHE_DIR", Path.home() / ".cache" / "curvvae"))


def _cpu_signature() -> str:
    # -march=native: a library built for one CPU must not be reused on another.
    try:
        text = Path("/proc/cpuinfo").read_text()
        flags = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    except OSError:
        flags = ""
    return platform.machine() + flags


def load(source: Path, flags: list[str], *, py: bool = False) -> ctypes.CDLL:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise NativeUnavailable("no C compiler (cc/gcc) found")
    src = source.read_bytes()
    key = hashlib.sha256(src + " ".join(flags).encode() + cc.encode() + _cpu_signature().encode()).hexdigest()[:16]
    out = cache_dir() / f"{source.stem.lstrip('_')}-{key}.so"
    if not out.exists():
        tmp = None
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
            os.close(fd)
            subprocess.run([cc, *flags, "-shared", "-fPIC", "-o", tmp, str(source), "-lm"], check=True,
                           capture_output=True, text=True)
            os.replace(tmp, out)
        except (OSError, subprocess.CalledProcessError) as e:
            if tmp and os.path.exists(tmp):
                os.unlink(tmp)
            detail = getattr(e, "stderr", "") or str(e)
            raise NativeUnavailable(f"compiling {source.name} failed: {detail.strip()[:500]}") from None
    try:
        return (ctypes.PyDLL if py else ctypes.CDLL)(str(out))
    except OSError as e:
        raise NativeUnavailable(f"loading {out} failed: {e}") from None


class Library:
    """One C file, loaded once per process on first `get()`.

    `signatures`: name -> (restype, argtypes), declared on load. `check(lib)` returns an error text
    when the library does not fit its Python side (a struct size, a vector width), else None.
    """

    def __init__(self, source: Path, flags: list[str], signatures: Mapping[str, tuple[Any, list]], *,
                 check: Callable[[ctypes.CDLL], str | None] | None = None, py: bool = False) -> None:
        self.source, self.flags, self.signatures, self.check, self.py = source, flags, signatures, check, py
        self._lib: ctypes.CDLL | None = None
        self._error: str | None = None

    def get(self) -> ctypes.CDLL | None:
        """The library, or None (then `error` says why)."""
        if self._lib is None and self._error is None:
            try:
                lib = load(self.source, self.flags, py=self.py)
            except NativeUnavailable as e:
                self._error = str(e)
                return None
            for name, (res, args) in self.signatures.items():
                fn = getattr(lib, name)
                fn.restype, fn.argtypes = res, args
            self._error = self.check(lib) if self.check is not None else None
            if self._error is None:
                self._lib = lib
        return self._lib

    def require(self) -> ctypes.CDLL:
        """The library, or NativeUnavailable saying why."""
        lib = self.get()
        if lib is None:
            raise NativeUnavailable(self._error or f"{self.source.name} unavailable")
        return lib

    @property
    def error(self) -> str | None:
        """Why the library is unavailable (None when it loads)."""
        self.get()
        return self._error
