"""No default, bound or constant is declared twice: every named quantity has one owner, the others refer to it.

The walk reads the source of curvvae/, services/ and proto/curvvae_proto/ (never imports it) and collects
every literal it finds declared under a name:

  const    a module-level `NAME = 5.0`
  default  a class attribute `name: T = 5.0` (dataclass fields, a message's fields), the default of
           `setting(5.0, ...)` or `wire(spec, 5.0)`, a flag's `add_argument("--name", default=5.0)`
  min/max  `setting(..., min=0, max=10)`, and the two bounds of a message field's `Int(lo, hi)` or
           `Float(lo, hi)` spec

Two declarations are the same quantity when their names agree once lower-cased and stripped of units
(`tilt_tol_deg` and `--tilt-tol`), or when one name ends with the other's words (`latent_bound` and
`bound`). The same quantity with the same literal value in two places (two files, or two classes) is a
duplicate: one of them must take the value from the other. Values that mean "nothing" or "one" (0, 1,
True, False, None, "", ()) say too little to be the same quantity: booleans, empty values and 0 (off,
none) are left out, and 1 counts only under names of two or more words (`tilt_tol_deg = 1.0`). A flag
stands where the function that adds it stands (`--bound` of `_add_latent_commands` is a latent's bound).

Nothing is exempt. The flags take their defaults from the configs they fill (`default=TrainConfig.batch_size`),
the settings from the service cores and the wire, the library from the wire where both state a value (the
arm's joint count), and the tools from the service they drive. The published checkpoint's dimensions in
curvvae/importers.py are facts about that file and are named as the authors' (`AUTHORS_LATENT_DIM`), apart
from the project's defaults that happen to equal them.
"""

from __future__ import annotations

import ast
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[1]
ROOTS = (REPO / "curvvae", REPO / "services", REPO / "proto" / "curvvae_proto")

# trailing words that name a unit, not a quantity
UNITS = {"deg", "rad", "s", "ms", "us", "m", "mm", "hz", "px", "n", "nm", "kg", "m3", "s2", "s3", "pct"}
SPECS = {"Int", "Float"}  # the proto's numeric field specs: (lo, hi, ...)


@dataclass(frozen=True)
class Declaration:
    name: str  # as written: "tilt_tol_deg", "--tilt-tol", "MAX_LATENTS"
    kind: str  # const, default, min, max
    value: Any
    where: str  # "curvvae/latent_search.py:71 SearchConfig"
    owner: str  # the file and class (or module) it belongs to

    @property
    def words(self) -> tuple[str, ...]:
        """The name's words without its unit and without a leading "default"."""
        return self._split()[0]

    @property
    def unit(self) -> tuple[str, ...]:
        return self._split()[1]

    def _split(self) -> tuple[tuple[str, ...], tuple[str, ...]]:
        words = [w for w in self.name.lstrip("-_").replace("-", "_").lower().split("_") if w]
        if len(words) > 1 and words[0] == "default":
            words.pop(0)
        if len(words) > 1 and words[-1] == "default":
            words.pop()
        unit: list[str] = []
        while len(words) > 1 and words[-1] in UNITS:
            unit.insert(0, words.pop())
        return tuple(words), tuple(unit)

    @property
    def file(self) -> str:
        return self.owner.split(" ")[0]

    def __str__(self) -> str:
        return f"{self.where}: {self.name} ({self.kind}) = {self.value!r}"


def _literal(node: ast.AST) -> Any:
    """The node's value when it is a plain literal (numbers, strings, tuples of them), else a sentinel."""
    try:
        value = ast.literal_eval(node)
    except (ValueError, TypeError, SyntaxError, MemoryError, RecursionError):
        return _NOT
    ok = lambda v: isinstance(v, (int, float, str)) or v is None  # noqa: E731
    if isinstance(value, (tuple, list)) and all(ok(v) for v in value):
        return tuple(value)
    return value if ok(value) else _NOT


_NOT = object()


def _call_name(node: ast.AST) -> str:
    if isinstance(node, ast.Call):
        f = node.func
        return f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
    return ""


def declarations(source: str, path: str) -> list[Declaration]:
    """Every named literal declared in one module's source (`path` names it in the findings)."""
    tree = ast.parse(source)
    out: list[Declaration] = []

    def add(name: str, kind: str, node: ast.AST, owner: str, line: int) -> None:
        value = _literal(node)
        if value is not _NOT and not isinstance(value, bool) and value not in (None, "", ()):
            out.append(Declaration(name, kind, value, f"{path}:{line} {owner}".rstrip(), f"{path} {owner}"))

    def field(name: str, value: ast.AST, owner: str, line: int) -> None:
        call = _call_name(value)
        if call == "setting":
            if value.args:
                add(name, "default", value.args[0], owner, line)
            for kw in value.keywords:
                if kw.arg in ("min", "max"):
                    add(name, kw.arg, kw.value, owner, line)
        elif call == "wire":
            spec = value.args[0] if value.args else None
            if len(value.args) > 1:
                add(name, "default", value.args[1], owner, line)
            if _call_name(spec) in SPECS:
                for kind, arg in zip(("min", "max"), spec.args):
                    add(name, kind, arg, owner, line)
        elif call in ("field", "dataclasses.field"):
            for kw in value.keywords:
                if kw.arg == "default":
                    add(name, "default", kw.value, owner, line)
        else:
            add(name, "default", value, owner, line)

    for node in tree.body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            add(node.targets[0].id, "const", node.value, "", node.lineno)
        elif isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Tuple) \
                and isinstance(node.value, ast.Tuple) and len(node.targets[0].elts) == len(node.value.elts):
            for target, value in zip(node.targets[0].elts, node.value.elts):  # A, B = 1.5, 2.0
                if isinstance(target, ast.Name):
                    add(target.id, "const", value, "", node.lineno)
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.value is not None:
            add(node.target.id, "const", node.value, "", node.lineno)
        elif isinstance(node, ast.ClassDef):
            for item in node.body:
                if isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name) and item.value is not None:
                    field(item.target.id, item.value, node.name, item.lineno)
    seen: set[int] = set()  # flags: add_argument("--name", ..., default=literal), owned by their function
    for func in [f for f in ast.walk(tree) if isinstance(f, ast.FunctionDef)] + [tree]:
        for node in ast.walk(func):
            if id(node) in seen or _call_name(node) != "add_argument" or not node.args \
                    or not isinstance(node.args[0], ast.Constant) or not str(node.args[0].value).startswith("--"):
                continue
            seen.add(id(node))
            for kw in node.keywords:
                if kw.arg == "default":
                    add(node.args[0].value, "default", kw.value, getattr(func, "name", ""), node.lineno)
    return out


def _same_quantity(a: Declaration, b: Declaration) -> bool:
    """Whether two names name one quantity: the same words (and no two different units), or, for two
    declarations of one kind, the longer name's extra words already said by where the shorter one stands
    (`bound` of curvvae/latent_search.py's SearchConfig is the wire's `latent_bound`)."""
    if a.unit and b.unit and a.unit != b.unit:
        return False
    if a.words == b.words:
        return True
    bound = {"min", "max"}
    if (a.kind in bound or b.kind in bound) and a.kind != b.kind:
        return False  # a default and a bound are one quantity only under one name (max_latents)
    short, long = sorted((a, b), key=lambda d: len(d.words))
    n = len(short.words)
    context = short.owner.lower().replace("_", " ").replace("/", " ").replace(".", " ")
    return long.words[len(long.words) - n:] == short.words and all(
        w in context for w in long.words[:len(long.words) - n])


def pairs(decls: list[Declaration]) -> list[tuple[Declaration, Declaration]]:
    """Every two declarations of one quantity with the same value in two files."""
    return [(a, b) for i, a in enumerate(decls) for b in decls[i + 1:]
            if a.file != b.file and type(a.value) is type(b.value) and a.value == b.value and _same_quantity(a, b)
            and a.value != 0 and (a.value != 1 or min(len(a.words), len(b.words)) > 1)]


def duplicates(decls: list[Declaration]) -> list[str]:
    return [f"{a}  <->  {b}" for a, b in pairs(decls)]


def tree_declarations() -> list[Declaration]:
    return [d for root in ROOTS for p in sorted(root.rglob("*.py"))
            for d in declarations(p.read_text(), str(p.relative_to(REPO)))]


def test_no_default_is_declared_twice():
    found = sorted(duplicates(tree_declarations()))
    assert not found, "declared twice (take the value from one owner):\n" + "\n".join(found)


@pytest.mark.parametrize("path, owner_ref, literal, name, other", [
    ("curvvae/latent_search.py", "tilt_tol_deg: float = SEARCH_TILT_TOL_DEG", "tilt_tol_deg: float = 1.0",
     "tilt_tol_deg", "proto/curvvae_proto/messages.py"),
    ("services/model_server/core.py", "max_latents: int = MAX_LATENTS", "max_latents: int = 10000",
     "max_latents", "proto/curvvae_proto/messages.py"),
    ("services/planner/config.py", "setting(DURATION_S_DEFAULT,", "setting(6.4,",
     "duration_s", "proto/curvvae_proto/messages.py"),
    ("services/rt_controller/config.py", "setting(CORE.stale_timeout_s,", "setting(0.010,",
     "stale_timeout_s", "services/rt_controller/core.py"),
    ("curvvae/cli.py", "default=TrainConfig.batch_size", "default=256", "--batch-size", "curvvae/train.py"),
    ("curvvae/robot/gen3.py", "from curvvae_proto.messages import N_JOINTS\n", "N_JOINTS = 7\n",
     "N_JOINTS", "proto/curvvae_proto/messages.py"),
    ("services/planner/config.py", "setting(DEFAULT_MODEL,", 'setting("curvvae",',
     "model", "proto/curvvae_proto/messages.py"),
    ("services/trials/cli.py", "default=RunConfig.timeout_s", "default=90.0",
     "--timeout", "services/trials/runner.py"),
])
def test_a_duplicate_planted_in_a_copy_of_the_tree_is_found(path, owner_ref, literal, name, other):
    """The duplicates the settings and the wire had, put back into a copy of one file, are found again."""
    planted = (REPO / path).read_text()
    assert owner_ref in planted, f"{path} no longer refers to its owner as {owner_ref!r}"
    planted = planted.replace(owner_ref, literal, 1)
    decls = [d for d in tree_declarations() if d.file != path] + declarations(planted, path)
    found = [(a, b) for a, b in pairs(decls) if {a.file, b.file} == {path, other} and name in (a.name, b.name)]
    assert found, f"planting {literal!r} in {path} went unnoticed"


def test_the_walk_sees_every_kind_of_declaration():
    # the checker can only miss nothing if it reads these; a change of declaration style must keep it reading
    kinds = {(d.where.split(":")[0], d.name, d.kind) for d in tree_declarations()}
    for expected in [("services/runtime/config.py", "metrics_port", "max"),
                     ("proto/curvvae_proto/messages.py", "latent_bound", "max"),
                     ("curvvae/latent_search.py", "starts", "default"),
                     ("curvvae/cli.py", "--samples", "default")]:
        assert expected in kinds, expected


def test_a_planted_duplicate_is_found():
    core = textwrap.dedent("""
        @dataclass(frozen=True)
        class SearchConfig:
            tilt_tol_deg: float = 1.5
            starts: int = 64
    """)
    settings = textwrap.dedent("""
        TIMEOUT_S = 2.5
        @dataclass(frozen=True)
        class Settings(ServiceSettings):
            rate_hz: float = setting(500.0, help="h", min=10.0, max=4000.0)
            starts: int = setting(CORE.starts, help="h", min=1, max=1000)
    """)
    message = textwrap.dedent("""
        class Request(Message):
            tilt_tol_deg: float = wire(Float(0.0, 10.0, lo_open=True), 2.0)
            latent_bound: float = wire(Float(0.0, 100.0, lo_open=True), 3.0)
            rate_hz: float = wire(Float(10.0, 5000.0), 100.0)
    """)
    cli = textwrap.dedent("""
        def _add_latent_commands(p):
            p.add_argument("--tilt-tol", type=float, default=1.5, help="allowed tilt error")
            p.add_argument("--bound", type=float, default=3.0)
            p.add_argument("--timeout", type=float, default=2.5)
    """)
    decls = [d for src, path in ((core, "core.py"), (settings, "config.py"), (message, "messages.py"),
                                 (cli, "cli.py")) for d in declarations(src, path)]
    found = duplicates(decls)
    assert sorted(found) == sorted([
        "core.py:4 SearchConfig: tilt_tol_deg (default) = 1.5  <->  cli.py:3 _add_latent_commands: --tilt-tol "
        "(default) = 1.5",
        "config.py:2: TIMEOUT_S (const) = 2.5  <->  cli.py:5 _add_latent_commands: --timeout (default) = 2.5",
        "config.py:5 Settings: rate_hz (min) = 10.0  <->  messages.py:5 Request: rate_hz (min) = 10.0",
        "messages.py:4 Request: latent_bound (default) = 3.0  <->  cli.py:4 _add_latent_commands: --bound "
        "(default) = 3.0",
    ]), found
    # once one owner declares each of them and the others refer to it, nothing is found
    fixed = [d for d in decls if not (d.where.startswith("cli.py") or (d.owner == "messages.py Request"
                                                                       and d.name == "rate_hz"))]
    assert duplicates(fixed) == []


def test_unrelated_zeros_ones_and_flags_are_not_duplicates():
    a = declarations("class A:\n    retries: int = 1\n    enabled: bool = True\n    offset: float = 0.0\n", "a.py")
    b = declarations("class B:\n    retries: int = 1\n    enabled: bool = True\n    offset: float = 0.0\n", "b.py")
    assert duplicates(a + b) == []
    # different quantities that share a value are not the same quantity either
    c = declarations("class C:\n    rate_hz: float = 50.0\n", "c.py")
    d = declarations("class D:\n    speed_limit: float = 50.0\n", "d.py")
    assert duplicates(c + d) == []
