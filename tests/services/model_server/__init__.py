"""Helpers shared by the model server's tests."""

from __future__ import annotations

import shutil
from pathlib import Path

import curvvae
from services.model_server.core import ModelService, ModelStore, ServiceConfig

DEFAULTS = Path(curvvae.__file__).parent / "default_models"


def service_over(root: Path, names, default: str = "curvvae") -> ModelService:
    """A ModelService over copies of these shipped models in root, every one of them loaded."""
    for name in names:
        shutil.copytree(DEFAULTS / name, root / name)
    store = ModelStore(root)
    report = store.reload()
    assert sorted(report.loaded) == sorted(names), report.failed
    return ModelService(store, ServiceConfig(default_model=default))
