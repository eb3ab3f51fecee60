"""The model server's settings: the configuration they deploy is the core's default, and every setting is used."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from services.model_server.config import ModelServerSettings
from services.model_server.core import ServiceConfig
from services.runtime.config import ServiceSettings, load_settings
from tests.services.defaults import differences

MODEL_SERVER = Path(__file__).resolve().parents[3] / "services" / "model_server"


def test_the_deployed_configuration_is_the_cores_default():
    deployed = load_settings(ModelServerSettings, [], env={}).service_config()
    assert differences(ServiceConfig(), deployed) == []


def test_a_setting_that_drifts_from_the_core_is_found():
    s = load_settings(ModelServerSettings, ["--ood-mahalanobis", "4"], env={"CURVVAE_MAX_LATENTS": "10"})
    assert [d.split(":")[0] for d in differences(ServiceConfig(), s.service_config())] == [
        "ood_mahalanobis", "max_latents"]


def _other(value):
    if isinstance(value, bool):
        return not value
    if isinstance(value, (int, float)):
        return value * 0.5 + 1
    if isinstance(value, str):
        return value + "_other"
    if isinstance(value, Path):
        return value / "other"
    raise TypeError(f"no other value for {value!r}")


OWN = [f for f in dataclasses.fields(ModelServerSettings)
       if f.name not in {g.name for g in dataclasses.fields(ServiceSettings)}]


@pytest.mark.parametrize("field", OWN, ids=lambda f: f.name)
def test_every_model_server_setting_reaches_the_core_or_main(field):
    base = ModelServerSettings()
    changed = dataclasses.replace(base, **{field.name: _other(getattr(base, field.name))})
    if differences(base.service_config(), changed.service_config()):
        return
    assert f"settings.{field.name}" in (MODEL_SERVER / "main.py").read_text(), (
        f"{field.name} changes neither the core's configuration nor is read by main.py")
