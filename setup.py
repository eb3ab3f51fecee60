"""The native modules, compiled when the project is installed (`pip install -e .` / scripts/setup.sh).

C stays where a benchmark's figure needs it (docs/benchmarks.md holds the figures):

- services.rt_controller._tick, the controller's tick (kernel.py): "Controller timing", tick compute
  p99 within 300 µs at 500 Hz. The tick is one call into C; its law written as numpy takes over a
  hundred array operations per tick, at a microsecond or more each, and that is before decoding the
  state, the dynamics and encoding the effort that share the budget.
- services.planner._native, the inverse kinematics (ik.py) and the time law's two sweeps (timing.py):
  "Planning", p50 within 20 ms for a whole plan. An IK iteration as numpy costs a hundred times the
  C one and a plan runs hundreds of them; the sweeps walk every grid stage twice per law, a Python
  loop over a few hundred stages, several laws per plan.
- curvvae.models._fused_vae (and its x86-64-v3 / v4 builds), the training and decoding kernels
  (curvvae/models/fused.py): "Training speed", 1000 batches of the paper's setting within 4 s; the
  same losses through autograd take several times that, in the same run.

The idle-priority spinners of `keep_cpu_awake` are Python (services/runtime/realtime.py): no figure
needs them fast, only off the loop's GIL, which a child process gives.

The bindings are the CPython C API through one header, curvvae/native.h, rather than a binding
generator. Every function of two or more arguments takes them by name only (METH_FASTCALL |
METH_KEYWORDS: a positional call is a TypeError that shows the signature), so two arrays of the same
size cannot be passed in each other's place; every array argument is checked for its element type,
its length or shape, its order and that it is writable where written, and an error names the function
and the argument. The vectorcall hands the names over as the caller's constant tuple, so a call allocates
nothing (the realtime tick calls through it) and costs tens of nanoseconds more than a positional
one. cffi in API mode calls positionally and wraps each array in Python first; Cython's memoryviews
check the type and the number of dimensions but not the lengths, and their errors do not name the
argument; nanobind is C++. Each would add a build dependency and a second layer for about as many
lines as the checks take here. A call keeps the GIL: releasing it around a call of a few
microseconds would let any other thread take the realtime loop's place.

Each module is compiled with the SHA-256 of its C file and every file it includes
(CURVVAE_SOURCE_SHA256, CURVVAE_SOURCES: curvvae.native.source_digest, the function the check at import
uses), and exposes them; `curvvae.native.require` refuses a module whose sources in the tree have
changed since, saying to reinstall, so an edited .c never runs as its old build.

Nothing is compiled at run time; a module that failed to build fails the install, and a service whose
module is missing refuses to start, naming it. No -march=native: what is installed computes the same
on every machine of its architecture, except where a module picks an instruction-set variant at run
time (the training kernels), which changes rounding only.
"""

import importlib.util
import platform
import re
from pathlib import Path

from setuptools import Extension, setup

ROOT = Path(__file__).resolve().parent
INCLUDE = ["curvvae"]  # curvvae/native.h, the bindings' shared part

# curvvae/native.py by its path: it imports nothing from the project, so the build needs none of it
_spec = importlib.util.spec_from_file_location("_curvvae_native", ROOT / "curvvae" / "native.py")
native = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(native)

# warnings that are bugs in this code base: a prototype, a pointer or an integer that does not fit
_STRICT = ["-std=c11", "-Wall", "-Werror=implicit-function-declaration", "-Werror=incompatible-pointer-types",
           "-Werror=int-conversion", "-Werror=return-type"]
_QUOTED_INCLUDE = re.compile(r'^\s*#\s*include\s+"([^"]+)"', re.M)


def sources(source: str) -> list[str]:
    """`source` and every file it includes with #include "...", transitively, found beside the including
    file or in INCLUDE, as paths relative to ROOT: what the module is built from."""
    out: list[str] = []

    def visit(rel: str) -> None:
        if rel in out:
            return
        out.append(rel)
        here = (ROOT / rel).parent
        for name in _QUOTED_INCLUDE.findall((ROOT / rel).read_text()):
            found = next((d / name for d in (here, *(ROOT / i for i in INCLUDE)) if (d / name).is_file()), None)
            if found is None:
                raise FileNotFoundError(f'{rel} includes "{name}", which is neither beside it nor in {INCLUDE}')
            visit(found.resolve().relative_to(ROOT).as_posix())

    visit(source)
    return out


def _module(name: str, source: str, flags: list[str], libraries: tuple[str, ...] = ()) -> Extension:
    files = sources(source)
    digest = native.source_digest(ROOT, files)
    return Extension(name, [source], include_dirs=INCLUDE, extra_compile_args=_STRICT + flags,
                     libraries=list(libraries), depends=files[1:],
                     define_macros=[("CURVVAE_SOURCE_SHA256", f'"{digest}"'),
                                    ("CURVVAE_SOURCES", f'"{":".join(files)}"')])


# The training and decoding kernels (curvvae/models/fused.py): GCC vector extensions, 8 floats wide. Built
# once for the architecture's baseline and, on x86-64, again through two one-line wrappers for x86-64-v3
# (AVX2 + FMA) and x86-64-v4 (AVX-512); fused.py imports the best one the CPU runs. -ffp-contract=fast:
# -std=c11 alone turns multiply-add contraction off. -fno-wrapv undoes Python's -fwrapv (meant for CPython's
# own code); for v4, -mprefer-vector-width=256 keeps the auto-vectorised loops (the Adam update) off 512-bit
# registers, which downclock Skylake-AVX512 cores (the kernels' own vectors are 256-bit and get AVX-512's
# 32 registers either way); both shortened the single-threaded training step. -fassociative-math did not,
# so results keep the source's order.
_FUSED = ["-O3", "-ffp-contract=fast", "-fno-math-errno", "-fno-trapping-math", "-fno-wrapv", "-Wno-psabi",
          "-pthread"]
_FUSED_LEVELS = {"_fused_vae_v3": ["-march=x86-64-v3"],
                 "_fused_vae_v4": ["-march=x86-64-v4", "-mprefer-vector-width=256"]}


ext_modules = [
    # the realtime controller's tick (services/rt_controller/kernel.py): no FMA contraction, so its rounding
    # does not depend on what the compiler fuses
    _module("services.rt_controller._tick", "services/rt_controller/_tick.c",
            ["-O2", "-ffp-contract=off", "-fno-math-errno"], ("m",)),
    # the planner's inverse kinematics (services/planner/ik.py) and the time law's sweeps (timing.py): no FMA
    # contraction, so a plan's doubles do not depend on what the compiler fuses (a replayed command plans the same)
    _module("services.planner._native", "services/planner/_native.c", ["-O2", "-ffp-contract=off", "-fno-math-errno"],
            ("m",)),
    # the training and decoding kernels, baseline build (fused.py)
    _module("curvvae.models._fused_vae", "curvvae/models/_fused_vae.c", _FUSED, ("m", "pthread")),
]
if platform.machine().lower() in ("x86_64", "amd64"):
    ext_modules += [_module(f"curvvae.models.{name}", f"curvvae/models/{name}.c", _FUSED + level, ("m", "pthread"))
                    for name, level in _FUSED_LEVELS.items()]

setup(ext_modules=ext_modules)
