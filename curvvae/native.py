"""Compile a C file of this package once per machine and load it with ctypes.

`load(source, flags)` builds `source` with the system C compiler into the cache
(CURVVAE_CACHE_DIR, default ~/.cache/curvvae), keyed by the source, the flags,
the compiler and the CPU (for -march=native), and returns the loaded library;
`NativeUnavailable` says why when that is impossible (no compiler, a compile
error), so callers can fall back to their Python path. The build writes a
temporary file and renames it, so concurrent processes never load a half-
written library.

`Library(source, flags, signatures)` is the per-process side: built and loaded
on first use, its functions' ctypes signatures declared, an optional check of
the library against its Python side, and the reason when it is unavailable,
all once per process (every C file of the project goes through one).

`py=True` loads with `ctypes.PyDLL`: calls keep the GIL. That is what a
microsecond kernel on a realtime thread wants — `CDLL` releases and re-takes
the GIL around every call, and another thread may take it in between.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

__all__ = ["NativeUnavailable", "Library", "load", "cache_dir"]


class NativeUnavailable(RuntimeError):
    """The C library cannot be built or loaded here; the message says why."""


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
