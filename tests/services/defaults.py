"""Compare a service core's own default configuration with the one its settings deploy, field by field."""

from __future__ import annotations

import dataclasses
import math
from typing import Any


def differences(core: Any, deployed: Any, prefix: str = "") -> list[str]:
    """Every field (nested dataclasses followed) whose values differ, as 'path: core X, deployed Y'.

    The fields come from the dataclass itself, so a field added to the core is compared too. Numbers
    agree within 1e-12 relative (a setting in mm or degrees converts back to m or rad).
    """
    assert type(core) is type(deployed), f"{prefix or 'config'}: {type(core).__name__} vs {type(deployed).__name__}"
    out: list[str] = []
    for f in dataclasses.fields(core):
        a, b = getattr(core, f.name), getattr(deployed, f.name)
        if dataclasses.is_dataclass(a):
            out += differences(a, b, f"{prefix}{f.name}.")
        elif not _same(a, b):
            out.append(f"{prefix}{f.name}: core {a!r}, deployed {b!r}")
    return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        return (isinstance(a, (int, float)) and isinstance(b, (int, float)) and not isinstance(a, bool)
                and not isinstance(b, bool) and math.isclose(a, b, rel_tol=1e-12, abs_tol=0.0))
    return type(a) is type(b) and a == b
