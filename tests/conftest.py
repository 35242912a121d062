"""Fixtures: every test runs against a temporary Minari root and, unless it says otherwise, a
small test zoo (``helpers.make_zoo``; the shipped zoo is tested on its own in test_zoo.py)."""
from __future__ import annotations

import pytest

from helpers import SMALL, environment, make_zoo


@pytest.fixture(scope="session")
def session_env(tmp_path_factory):
    root = tmp_path_factory.mktemp("minari")
    zoo = tmp_path_factory.mktemp("zoo")
    make_zoo(zoo)
    return {"MINARI_DATASETS_PATH": str(root), "IMITATE_DATA_ZOO": str(zoo)}


@pytest.fixture(autouse=True)
def isolated(session_env, monkeypatch):
    for key, value in session_env.items():
        monkeypatch.setenv(key, value)
    return session_env


@pytest.fixture
def fresh_root(tmp_path, monkeypatch):
    """An empty Minari root of the test's own (for builds that must start from nothing)."""
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


@pytest.fixture(scope="session")
def small_dataset(session_env):
    from imitate_data import load_dataset

    with environment(session_env):
        return load_dataset("hopper-random+expert", sizes=SMALL, progress=False)
