"""Shared fixtures; shared data and helpers live in ``known_answers.py`` (importable: ``pythonpath = tests``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from known_answers import PROBLEMS, load_bundled


@pytest.fixture
def problems_dir() -> Path:
    return PROBLEMS


@pytest.fixture
def bundled():
    """``bundled(name)``: a bundled problem file, loaded."""
    return load_bundled


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261219)
