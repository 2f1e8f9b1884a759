"""Helpers of the integration tests, as fixtures (tests/conftest.py has the library-wide ones).

- `scrape(port)`: the text a service's Prometheus endpoint serves on loopback;
- `metric(text, line_prefix)`: the value of the first exported line starting with the prefix
  (an AssertionError naming it when it is not exported).
"""

from __future__ import annotations

import urllib.request

import pytest


def _scrape(port: int) -> str:
    return urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()


def _metric(text: str, line_prefix: str) -> float:
    for line in text.splitlines():
        if line.startswith(line_prefix):
            return float(line.rsplit(" ", 1)[1])
    raise AssertionError(f"{line_prefix} not exported")


@pytest.fixture
def scrape():
    return _scrape


@pytest.fixture
def metric():
    return _metric
