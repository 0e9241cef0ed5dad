"""Shared test setup: a private asset cache, the `slow` marker policy, and seeded global
random generators.

Slow tests (marked ``@pytest.mark.slow``) run when ``CI=true`` or ``MORE_SLOW=1``;
a plain local ``pytest`` skips them so the edit-test loop stays short.
"""

from __future__ import annotations

import os
import random
import sys

import pytest


def pytest_configure(config: pytest.Config) -> None:
    if "MORE_CACHE_DIR" not in os.environ:
        cache = config.cache.mkdir("more-assets") if config.cache else None
        if cache is not None:
            os.environ["MORE_CACHE_DIR"] = str(cache)


def _slow_enabled() -> bool:
    return os.environ.get("CI", "").lower() == "true" or os.environ.get("MORE_SLOW") == "1"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if _slow_enabled():
        return
    skip = pytest.mark.skip(reason="slow: set MORE_SLOW=1 (CI=true runs it)")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True)
def _seeded_generators() -> None:
    """Every test starts from the same global random state, whatever ran before it in the
    process: a model built with unseeded initial weights (torch's global generator) drew
    other weights from run to run, and a test whose result hung on them was flaky."""
    random.seed(0)
    if "numpy" in sys.modules:
        sys.modules["numpy"].random.seed(0)
    if "torch" in sys.modules:
        sys.modules["torch"].manual_seed(0)
