"""Shared synthetic sets: a small one (4 subjects, fast) and the default one (12 subjects)."""

import pytest

from curvvae.data.clean import clean_dataset
from curvvae.data.synth import synthesize


@pytest.fixture(scope="session")
def small_raw(tmp_path_factory):
    """4 subjects: the smallest set that still has a left-to-right subject."""
    d = tmp_path_factory.mktemp("small_raw")
    synthesize(d, subjects=4, seed=7)
    return d


@pytest.fixture(scope="session")
def small_clean(small_raw):
    return clean_dataset(small_raw)


@pytest.fixture(scope="session")
def default_clean(tmp_path_factory):
    d = tmp_path_factory.mktemp("default_raw")
    synthesize(d, subjects=12, seed=0)
    return clean_dataset(d)
